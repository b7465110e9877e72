"""Drives simulated in the streamer's own process on the wall clock (a timing run, not a
lockstep dry run) get wider watchdogs (drivers.virtual.in_process_watchdogs): a stall of the
interpreter looks like a silent drive there. On hardware the shipped watchdogs stand."""


def test_watchdogs_are_widened_only_for_drives_simulated_in_this_process_on_the_wall_clock():
    """The simulated drives share the interpreter with the streamer (a stall looks like a silent
    drive); on hardware the shipped watchdogs stand."""
    from dataclasses import replace

    from drivers.config import default_drives_path, load_drives_config
    from drivers.virtual import (IN_PROCESS_COMMAND_TIMEOUT, IN_PROCESS_FEEDBACK_CYCLES, IN_PROCESS_HEARTBEAT_TIMEOUT,
                                 in_process_watchdogs)

    shipped = load_drives_config(default_drives_path("cia402"))
    assert shipped.bus.interface == "virtual" and shipped.stream.feedback_timeout_cycles < IN_PROCESS_FEEDBACK_CYCLES
    dry = in_process_watchdogs(shipped)
    assert dry.stream.feedback_timeout_cycles == IN_PROCESS_FEEDBACK_CYCLES
    assert dry.protocol.command_timeout == IN_PROCESS_COMMAND_TIMEOUT > shipped.protocol.command_timeout
    assert dry.protocol.heartbeat_timeout == IN_PROCESS_HEARTBEAT_TIMEOUT > shipped.protocol.heartbeat_timeout
    hardware = replace(shipped, bus=replace(shipped.bus, interface="socketcan", channel="can0"))
    assert in_process_watchdogs(hardware) == hardware
