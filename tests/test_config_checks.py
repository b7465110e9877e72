"""Range checks of the drives and robot configs: every value outside its range is one
ConfigValueError naming the file, the line and column of the value, the table, the key and why;
the command line turns it into one line on stderr and exit code 2, before any bus is opened."""

from __future__ import annotations

import re
import tomllib
import uuid
from pathlib import Path

import can
import pytest

from drivers.config import load_drives_config
from drivers.protocol import UnknownFamilyError, device_factory, protocol_class
from command import main
from pbd.errors import ConfigError
from pbd.tomlconfig import ConfigValueError
from robot.config import load_robot_config

ROOT = Path(__file__).resolve().parent.parent
CIA402 = ROOT / "config" / "drives" / "panda_cia402.toml"
MIT = ROOT / "config" / "drives" / "panda_mit.toml"
PANDA = ROOT / "config" / "robots" / "panda.toml"


def edit(text: str, old: str, new: str, occurrence: int = 1) -> tuple[str, int]:
    """text with the `occurrence`-th line that starts with `old` replaced by `new` (one or more
    lines); and the 1-based number of that line."""
    lines = text.split("\n")
    hits = [i for i, line in enumerate(lines) if line.startswith(old)]
    i = hits[occurrence - 1]
    lines[i:i + 1] = new.split("\n")
    return "\n".join(lines), i + 1


def line_of(text: str, key: str, start: int) -> int:
    """The 1-based line, from `start` on, where `key = ...` is written."""
    for n, line in enumerate(text.split("\n")[start - 1:], start=start):
        if re.match(rf"{key}\s*=", line):
            return n
    raise AssertionError(key)


def bad_file(tmp_path: Path, source: Path, old: str, new: str, occurrence: int = 1) -> tuple[Path, int]:
    text, n = edit(source.read_text(), old, new, occurrence)
    path = tmp_path / source.name
    path.write_text(text)
    return path, n


# (source, line to replace, its replacement, occurrence, key, reason's words)
DRIVES_CASES = [
    (CIA402, "bitrate =", "bitrate = 0", 1, "bitrate", "nominal bit rate must be in 1..1000000 bit/s"),
    (CIA402, "bitrate =", "bitrate = -5", 1, "bitrate", "nominal bit rate"),
    (CIA402, "bitrate =", "bitrate = 2000000", 1, "bitrate", "nominal bit rate"),
    (CIA402, "fd =", "fd = true\ndata_bitrate = 500000", 1, "data_bitrate", "data bit rate must be in 1000000.."),
    (CIA402, "max_load =", "max_load = 0.0", 1, "max_load", "share"),
    (CIA402, "max_load =", "max_load = 1.5", 1, "max_load", "share"),
    (CIA402, "family =", 'family = "canopen"', 1, "family", "no such drive family (known: cia402, mit)"),
    (CIA402, "rate_hz =", "rate_hz = 0.0", 1, "rate_hz", "must be > 0 Hz"),
    (CIA402, "master_node_id =", "master_node_id = 0", 1, "master_node_id", "1..127"),
    (CIA402, "master_node_id =", "master_node_id = 3", 1, "master_node_id", "node id of panda_joint3"),
    (CIA402, "heartbeat_period =", "heartbeat_period = 0.001", 1, "heartbeat_period", "more often than the cycles"),
    (CIA402, "heartbeat_timeout =", "heartbeat_timeout = 0.02", 1, "heartbeat_timeout", "must exceed heartbeat_period"),
    (CIA402, "command_timeout =", "command_timeout = 0.005", 1, "command_timeout", "at least two cycles"),
    (CIA402, "following_error_time =", "following_error_time = 0.0002", 1, "following_error_time",
     "whole milliseconds"),
    (CIA402, "approach_speed =", "approach_speed = 0.0", 1, "approach_speed", "share"),
    (CIA402, "feedback_timeout_cycles =", "feedback_timeout_cycles = 0", 1, "feedback_timeout_cycles", ">= 1"),
    (CIA402, "start_tolerance =", "start_tolerance = -0.1", 1, "start_tolerance", "must be > 0"),
    (CIA402, "node_id =", "node_id = 2", 3, "node_id", "node id of panda_joint2 too"),
    (CIA402, "node_id =", "node_id = 128", 1, "node_id", "1..127"),
    (CIA402, "direction =", "direction = 0", 2, "direction", "1 or -1"),
    (CIA402, "scale =", "scale = 0.0", 1, "scale", "must be > 0"),
    (CIA402, "upper =", "upper = -3.0", 1, "upper", "above lower"),
    (CIA402, "velocity =", "velocity = 0.0", 1, "velocity", "must be > 0"),
    (CIA402, "jerk =", "jerk = -1.0", 8, "jerk", "must be > 0"),
    (CIA402, 'name = "panda_joint2"', 'name = "panda_joint1"', 1, "name", "again"),
    (MIT, "kp =", "kp = 600.0", 1, "kp", "kp_max"),
    # watchdogs too loose to fire
    (CIA402, "path_tolerance =", "path_tolerance = 1e9", 1, "path_tolerance", "at most 0.5 rad or m"),
    (CIA402, "path_tolerance =", "path_tolerance = 0.05", 1, "path_tolerance",
     "below the smallest joint range (panda_finger_joint1: 0.04)"),
    (CIA402, "start_tolerance =", "start_tolerance = 0.04", 1, "start_tolerance", "at most path_tolerance 0.03"),
    (CIA402, "feedback_timeout_cycles =", "feedback_timeout_cycles = 1000000", 1, "feedback_timeout_cycles",
     "beyond [protocol] command_timeout 0.05 s"),
    (CIA402, "deadline_miss_limit =", "deadline_miss_limit = 13", 1, "deadline_miss_limit",
     "13 late cycles in a row are 0.052 s at 250 Hz, beyond [protocol] command_timeout"),
    (MIT, "rest_cycles =", "rest_cycles = 5\nlate_factor = 50.0", 1, "late_factor", "beyond [protocol] command_timeout"),
    (CIA402, "heartbeat_timeout =", "heartbeat_timeout = 65.0", 1, "heartbeat_timeout", "at most 1 s"),
    (CIA402, "heartbeat_timeout =", "heartbeat_timeout = 0.3", 1, "heartbeat_timeout", "at most 10 heartbeat periods"),
    (CIA402, "command_timeout =", "command_timeout = 30.0", 1, "command_timeout", "at most 0.25 s"),
    (CIA402, "following_error_window =", "following_error_window = 1.0", 1, "following_error_window", "at most 0.5"),
    (MIT, "following_error_window =", "following_error_window = 0.02", 8, "following_error_window",
     "at most 0.01 (the lesser of 0.5 and 0.25 of the joint's range 0.04)"),
    (MIT, "upper =", "upper = 20.0", 1, "upper", "p_max"),
]


@pytest.mark.parametrize("source, old, new, occurrence, key, reason", DRIVES_CASES,
                         ids=[f"{c[0].stem}-{c[2].split(chr(10))[-1]}" for c in DRIVES_CASES])
def test_an_out_of_range_drives_value_is_named_with_its_file_line_and_key(tmp_path, source, old, new,
                                                                          occurrence, key, reason):
    assert load_drives_config(source).joints  # the shipped file passes, this one value breaks it
    path, n = bad_file(tmp_path, source, old, new, occurrence)
    with pytest.raises(ConfigValueError) as info:
        load_drives_config(path)
    exc = info.value
    assert exc.key == key and exc.line == line_of(path.read_text(), key, n)
    assert str(exc).startswith(f"{path}:{exc.line}:") and f"{key} = " in str(exc) and reason in str(exc)
    assert "\n" not in str(exc) and "np." not in str(exc)


def test_a_registered_drive_family_without_its_own_checks_is_an_error_not_a_silent_skip(monkeypatch):
    """Every family in the protocol registry has its checks (FAMILY_CHECKS); one registered
    without them is a MissingFamilyChecks when a config names it, never checks skipped."""
    import drivers.config as config_mod
    import drivers.protocol as protocol_mod

    assert set(config_mod.FAMILY_CHECKS) == set(protocol_mod.families())
    monkeypatch.setitem(protocol_mod.PROTOCOLS, "newbus", "drivers.cia402.master:CiA402Protocol")
    text = MIT.read_text().replace('family = "mit"', 'family = "newbus"')
    with pytest.raises(config_mod.MissingFamilyChecks, match=r"'newbus' is registered .* no checks in "
                                                              r"drivers.config.FAMILY_CHECKS"):
        config_mod.drives_config_from_dict(tomllib.loads(text))


def test_a_drive_family_the_registry_does_not_have_is_a_config_error_not_a_key_error():
    for lookup in (protocol_class, device_factory):
        with pytest.raises(UnknownFamilyError) as info:
            lookup("canopen")
        assert isinstance(info.value, ConfigError) and info.value.known == ["cia402", "mit"]


ROBOT_CASES = [
    ("scale =", "scale = 0.0", 1, "scale", "nonzero"),
    ("joint_margin =", "joint_margin = -0.01", 1, "joint_margin", ">= 0"),
    ("max_iterations =", "max_iterations = 0", 1, "max_iterations", ">= 1"),
    ("position_tolerance =", "position_tolerance = 0.0", 1, "position_tolerance", "must be > 0 m"),
    ("check_stride =", "check_stride = 0", 1, "check_stride", ">= 1"),
    ("knot_interval =", "knot_interval = 0.0001", 1, "knot_interval", "shorter than a control cycle"),
    ("acceleration_margin =", "acceleration_margin = 1.5", 1, "acceleration_margin", "share"),
]


@pytest.mark.parametrize("old, new, occurrence, key, reason", ROBOT_CASES, ids=[c[1] for c in ROBOT_CASES])
def test_an_out_of_range_robot_value_is_named_with_its_file_line_and_key(tmp_path, old, new, occurrence, key, reason):
    assert load_robot_config(PANDA).timing.rate_hz > 0
    path, n = bad_file(tmp_path, PANDA, old, new, occurrence)
    with pytest.raises(ConfigValueError) as info:
        load_robot_config(path)
    exc = info.value
    assert exc.key == key and exc.line == n and reason in str(exc)
    assert str(exc).startswith(f"{path}:{n}:")


def test_a_posture_of_names_is_refused_before_the_model_sees_it(tmp_path):
    path, n = bad_file(tmp_path, PANDA, "posture =", 'posture = ["up", 0, 0, -2, 0, 2, 0.8]')
    with pytest.raises(ConfigValueError, match=r"\[ik\] posture = \[\"up\", 0, 0, -2, 0, 2, 0.8\]: must list a finite"):
        load_robot_config(path)


# --- the command line: one line, exit code 2, no frame on the bus, nothing written -------------


def _on_fresh_channel(tmp_path: Path, source: Path, old: str, new: str, occurrence: int = 1) -> tuple[Path, str]:
    channel = f"cfgtest-{uuid.uuid4().hex[:8]}"
    text, _ = edit(source.read_text(), 'channel = "pbd-can0"', f'channel = "{channel}"')
    text, _ = edit(text, old, new, occurrence)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path, channel


COMMANDS = {
    "execute": lambda drives, out: ["execute", str(ROOT / "tests" / "data" / "missing.csv"), "--drives", drives,
                                    "--log", out],
    "drives": lambda drives, out: ["drives", "status", "--drives", drives],
    "teach": lambda drives, out: ["teach", "--from", "robot", "--drives", drives, "--out", out, "--duration", "0.3"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("old, new, occurrence, expect", [
    ("bitrate =", "bitrate = 0", 1, "[bus] bitrate = 0: the nominal bit rate must be in 1..1000000 bit/s"),
    ("bitrate =", "bitrate = -5", 1, "[bus] bitrate = -5: the nominal bit rate must be in 1..1000000 bit/s"),
    ("family =", 'family = "canopen"', 1, '[protocol] family = "canopen": no such drive family (known: cia402, mit)'),
    ("node_id =", "node_id = 1", 2, "[[joints]] #2 (panda_joint2) node_id = 1: is the node id of panda_joint1 too"),
])
def test_a_bad_drives_value_on_the_command_line_is_one_line_exit_2_and_nothing_sent(
        tmp_path, capsys, command, old, new, occurrence, expect):
    path, channel = _on_fresh_channel(tmp_path, CIA402, old, new, occurrence)
    out = tmp_path / "out"
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        code = main(COMMANDS[command](str(path), str(out)))
        assert listener.recv(timeout=0.2) is None
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and expect in err and err.startswith(f"pbd {command}: {path}:"), err
    assert not out.exists()


def test_a_config_saved_with_a_byte_order_mark_reads_as_without_one(tmp_path):
    """Editors on Windows save UTF-8 with a byte-order mark; tomllib alone refuses it."""
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + CIA402.read_bytes())
    from dataclasses import replace

    assert replace(load_drives_config(path), source="") == replace(load_drives_config(CIA402), source="")
