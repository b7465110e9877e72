"""The DBC (CAN database, the format of Vector's CANdb++ that cantools, SavvyCAN and most CAN
tools read) of a drives config's MIT-mode frames: per joint a command message at its node id and
a reply message at codec.REPLY_BASE + node id, as drivers.mit.master and drivers.mit.device
send them.

Method: every field of drivers.mit.codec is a DBC signal with the codec's linear fixed-point
map as its scaling, value = raw * (max - min) / (2^bits - 1) + min (codec.to_uint and
codec.from_uint), min and max the config's [protocol.mit] ranges. The codec packs the fields
most significant bit first into one big-endian bit string, so every signal is in Motorola byte
order (@0) and its start bit is its most significant bit in DBC's numbering (byte * 8 + bit,
bit 7 the byte's most significant one).

Units (the motor side: motor = direction * scale * joint + offset, per joint in the config):
position rad, velocity rad/s, kp N m/rad, kd N m s/rad, torque N m, temperatures deg C.

The special frames (FF x7, then FB clear error, FC enable, FD disable, FE set zero) share the
command's CAN id, and a DBC has one message per id. They decode as the command message with
every field at all ones; the torque field's raw values 0xFFB..0xFFE carry their names (VAL_),
so that a decoder shows e.g. ``Torque: enable frame``. The master sends no torque feed-forward
(raw 0x800 = 0 N m), so in its logs these names mark the special frames only.

drivers/data/mit.dbc is this module's output for the shipped MIT config:

    python -m drivers.mit.dbc drivers/data/panda_mit.toml > drivers/data/mit.dbc

Sources: Vector, "DBC File Format Documentation" 1.0.5 (message, signal, comment, attribute and
value-table syntax); drivers.mit.codec (the frame layouts).
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from drivers.config import DrivesConfig, JointDrive, default_drives_path, load_drives_config
from drivers.mit import codec
from pbd.errors import ConfigError, PbdError

SHIPPED = Path(__file__).resolve().parent.parent / "data" / "mit.dbc"  # for the shipped MIT config
MASTER = "pbd_master"  # the DBC node that sends the commands
FRAME_BYTES = 8

# The names a decoder shows for the special frames, keyed by codec.SPECIAL's names.
SPECIAL_NAMES = {"clear": "clear error frame", "enable": "enable frame", "disable": "disable frame",
                 "zero": "set zero frame"}
STATE_NAMES = {codec.STATE_DISABLED: "disabled", codec.STATE_ENABLED: "enabled", **codec.ERROR_TEXT}


@dataclass(frozen=True)
class Field:
    """One signal: name; offset and bits: where it is in the frame's big-endian bit string (bit 0
    the most significant bit of byte 0); lo, hi: the physical values of raw 0 and raw 2^bits - 1
    [unit]; unit; what it is and a note (the signal's comment)."""

    name: str
    offset: int
    bits: int
    lo: float
    hi: float
    unit: str
    what: str
    note: str = ""

    @property
    def start_bit(self) -> int:
        """DBC's Motorola start bit: the most significant bit, byte * 8 + bit (7 = the byte's MSB)."""
        return (self.offset // 8) * 8 + 7 - self.offset % 8

    @property
    def factor(self) -> float:
        """[unit per raw step] the codec's quantisation step."""
        return (self.hi - self.lo) / ((1 << self.bits) - 1)


def command_fields(r) -> tuple[Field, ...]:
    """The command frame's fields for the packing ranges r (drivers.config.MITRanges)."""
    return (
        Field("Position", 0, 16, -r.p_max, r.p_max, "rad", "position setpoint"),
        Field("Velocity", 16, 12, -r.v_max, r.v_max, "rad/s", "velocity feed-forward"),
        Field("Kp", 28, 12, 0.0, r.kp_max, "N m/rad", "stiffness"),
        Field("Kd", 40, 12, 0.0, r.kd_max, "N m s/rad", "damping"),
        Field("Torque", 52, 12, -r.t_max, r.t_max, "N m", "torque feed-forward",
              "raw 0xFFB..0xFFE with every other bit set are the special frames (named in VAL_)"),
    )


def reply_fields(r) -> tuple[Field, ...]:
    """The reply frame's fields for the packing ranges r (drivers.config.MITRanges)."""
    return (
        Field("State", 0, 4, 0, 15, "", "0 disabled, 1 enabled, 8 and above a fault"),
        Field("DriverId", 4, 4, 0, 15, "", "the drive's node id modulo 16"),
        Field("Position", 8, 16, -r.p_max, r.p_max, "rad", "measured position"),
        Field("Velocity", 24, 12, -r.v_max, r.v_max, "rad/s", "measured velocity"),
        Field("Torque", 36, 12, -r.t_max, r.t_max, "N m", "estimated torque"),
        Field("MosfetTemperature", 48, 8, 0, 255, "degC", "driver MOSFET temperature"),
        Field("RotorTemperature", 56, 8, 0, 255, "degC", "rotor temperature"),
    )


def special_torque_raw() -> dict[int, str]:
    """The raw torque field of each special frame (codec.SPECIAL) -> the name a decoder shows."""
    return {((data[6] & 0xF) << 8) | data[7]: SPECIAL_NAMES[name] for data, name in codec.SPECIAL.items()}


def _number(x: float) -> str:
    """x as the shortest text that reads back as the same float ('0' for 0.0, '12.5')."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def _identifier(name: str) -> str:
    """A joint name as a DBC (C) identifier."""
    ident = re.sub(r"\W", "_", name)
    return ident if re.match(r"[A-Za-z_]", ident) else f"J_{ident}"


def _signal_line(f: Field, receiver: str) -> str:
    return (f" SG_ {f.name} : {f.start_bit}|{f.bits}@0+ ({_number(f.factor)},{_number(f.lo)}) "
            f"[{_number(f.lo)}|{_number(f.hi)}] \"{f.unit}\" {receiver}")


def _message(frame_id: int, name: str, sender: str, receiver: str, fields: tuple[Field, ...]) -> list[str]:
    return [f"BO_ {frame_id} {name}: {FRAME_BYTES} {sender}", *(_signal_line(f, receiver) for f in fields), ""]


def _signal_comment(frame_id: int, f: Field) -> str:
    unit = f" [{f.unit}]" if f.unit else ""
    scaling = (f"{f.bits} bit, raw 0..{(1 << f.bits) - 1} over [{_number(f.lo)}, {_number(f.hi)}]{unit}, "
               f"step {f.factor:.6g}")
    note = f"; {f.note}" if f.note else ""
    return f'CM_ SG_ {frame_id} {f.name} "{f.what}{unit}; {scaling}{note}";'


def _values(frame_id: int, signal: str, names: dict[int, str]) -> str:
    return f"VAL_ {frame_id} {signal} " + " ".join(f'{raw} "{text}"' for raw, text in sorted(names.items())) + " ;"


def _check_family(config: DrivesConfig) -> None:
    if config.protocol.family != "mit":
        raise ConfigError(f"{config.source}: the DBC describes MIT-mode frames; this config's drive family is "
                          f"{config.protocol.family!r}")


def dbc_text(config: DrivesConfig) -> str:
    """The DBC of the MIT-mode frames of `config` (an MIT drives config): one command message at
    each joint's node id, one reply message at codec.REPLY_BASE + node id, scaled with the
    config's [protocol.mit] ranges. ConfigError for another drive family."""
    _check_family(config)
    r = config.protocol.mit
    cycle_ms = round(1000.0 / config.protocol.rate_hz)
    nodes = {j.node_id: _identifier(j.name) for j in config.joints}
    body, comments, attributes, values = [], [], [], []
    comments.append(f'CM_ "MIT-mode actuator frames of {Path(config.source).name} ({config.protocol.model or "MIT"}, '
                    f'{config.protocol.rate_hz:g} Hz), written by drivers.mit.dbc; units on the motor side: '
                    f'motor = direction * scale * joint + offset per joint of that config";')
    comments.append(f'CM_ BU_ {MASTER} "the pbd master (drivers.mit.master)";')
    for j in config.joints:
        node, reply_id = nodes[j.node_id], codec.REPLY_BASE + j.node_id
        body += _message(j.node_id, f"{node}_command", MASTER, node, command_fields(r))
        body += _message(reply_id, f"{node}_reply", node, MASTER, reply_fields(r))
        comments += _joint_comments(j, node, reply_id, r)
        attributes += [f'BA_ "GenMsgCycleTime" BO_ {j.node_id} {cycle_ms};',
                       f'BA_ "GenMsgCycleTime" BO_ {reply_id} {cycle_ms};']
        values += [_values(j.node_id, "Torque", special_torque_raw()), _values(reply_id, "State", STATE_NAMES)]
    head = ['VERSION ""', "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_", "\tBA_DEF_DEF_", "", "BS_:", "",
            "BU_: " + " ".join([MASTER, *nodes.values()]), "", ""]
    defs = ['BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_DEF_ "GenMsgCycleTime" 0;']
    return "\n".join([*head, *body, *comments, *defs, *attributes, *values, ""])


def _joint_comments(j: JointDrive, node: str, reply_id: int, r) -> list[str]:
    out = [f'CM_ BU_ {node} "the MIT-mode actuator of {j.name} (node id {j.node_id})";',
           f'CM_ BO_ {j.node_id} "command to {j.name}: position, velocity, kp, kd, torque; also the special frames '
           f'FF x7 then FB clear error, FC enable, FD disable, FE set zero (Torque shows their names)";',
           f'CM_ BO_ {reply_id} "reply of {j.name} to every frame: state and id, position, velocity, torque, '
           f'temperatures";']
    out += [_signal_comment(j.node_id, f) for f in command_fields(r)]
    out += [_signal_comment(reply_id, f) for f in reply_fields(r)]
    return out


def main(argv: list[str] | None = None) -> int:
    """Write the DBC of a drives config (default: the shipped MIT one) to stdout or --out; a
    config that does not load, or is not MIT-mode, is one line on stderr and its exit code (2)."""
    parser = argparse.ArgumentParser(prog="python -m drivers.mit.dbc", description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", default=str(default_drives_path("mit")), help="an MIT drives config")
    parser.add_argument("--out", help="the DBC file to write (default: stdout)")
    args = parser.parse_args(argv)
    try:
        text = dbc_text(load_drives_config(args.config))
    except PbdError as exc:
        sys.stderr.write(f"{exc}\n")
        return exc.exit_code
    if args.out:
        Path(args.out).write_text(text, encoding="ascii")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
