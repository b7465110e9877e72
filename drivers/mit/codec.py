"""MIT-mode frames.

Command (8 bytes, to id = node id): position 16 bit, velocity 12, kp 12, kd 12, torque 12, each
a linear map of [min, max] onto the unsigned range:
``p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4] kd[3:0]|t[11:8] t[7:0]``.
Reply (8 bytes, to id = reply_base + node id): ``state<<4 | id`` then position 16, velocity 12,
torque 12, MOSFET temperature and rotor temperature [deg C] (the layout of the widespread
Damiao-style firmware). Special frames: FF x7 then FC enable, FD disable, FE set zero, FB clear
error. State nibble: 0 disabled, 1 enabled, 8 and above a fault (ERROR_TEXT).

drivers/data/mit.dbc describes these frames for cantools and other CAN tools (written from a
drives config by drivers.mit.dbc; tests/test_dbc.py holds it to this codec).
"""

from __future__ import annotations

import numpy as np

from drivers.config import MITRanges

ENABLE = bytes([0xFF] * 7 + [0xFC])
DISABLE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO = bytes([0xFF] * 7 + [0xFE])
CLEAR_ERROR = bytes([0xFF] * 7 + [0xFB])
SPECIAL = {ENABLE: "enable", DISABLE: "disable", SET_ZERO: "zero", CLEAR_ERROR: "clear"}
REPLY_BASE = 0x100

STATE_DISABLED, STATE_ENABLED = 0x0, 0x1
STATE_ERROR_MIN = 0x8  # states from here on are errors (ERROR_TEXT)
STATE_COMM_LOST, STATE_OVERLOAD = 0xD, 0xE
ERROR_TEXT = {
    0x8: "over-voltage",
    0x9: "under-voltage",
    0xA: "over-current",
    0xB: "MOSFET over-temperature",
    0xC: "rotor over-temperature",
    0xD: "communication lost (command timeout)",
    0xE: "overload (following error)",
}


def to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """x clipped to [lo, hi] and mapped onto 0 .. 2^bits - 1 (rounded)."""
    x = min(max(float(x), lo), hi)
    return int(round((x - lo) / (hi - lo) * ((1 << bits) - 1)))


def from_uint(u: int, lo: float, hi: float, bits: int) -> float:
    return lo + (hi - lo) * u / ((1 << bits) - 1)


def resolution(r: MITRanges) -> float:
    """The position step of the 16-bit field [rad]."""
    return 2 * r.p_max / 65535


def in_range(p: float, v: float, kp: float, kd: float, t: float, r: MITRanges) -> str | None:
    """Why a command cannot be packed without clipping (None if it can)."""
    for name, x, lo, hi in (("position", p, -r.p_max, r.p_max), ("velocity", v, -r.v_max, r.v_max),
                            ("kp", kp, 0.0, r.kp_max), ("kd", kd, 0.0, r.kd_max), ("torque", t, -r.t_max, r.t_max)):
        if not np.isfinite(x) or x < lo or x > hi:
            return f"{name} {x} outside [{lo}, {hi}]"
    return None


def pack_command(p: float, v: float, kp: float, kd: float, t: float, r: MITRanges) -> bytes:
    pi = to_uint(p, -r.p_max, r.p_max, 16)
    vi = to_uint(v, -r.v_max, r.v_max, 12)
    kpi = to_uint(kp, 0.0, r.kp_max, 12)
    kdi = to_uint(kd, 0.0, r.kd_max, 12)
    ti = to_uint(t, -r.t_max, r.t_max, 12)
    return bytes([pi >> 8, pi & 0xFF, vi >> 4, ((vi & 0xF) << 4) | (kpi >> 8), kpi & 0xFF,
                  kdi >> 4, ((kdi & 0xF) << 4) | (ti >> 8), ti & 0xFF])


def unpack_command(d: bytes, r: MITRanges) -> tuple[float, float, float, float, float]:
    pi = (d[0] << 8) | d[1]
    vi = (d[2] << 4) | (d[3] >> 4)
    kpi = ((d[3] & 0xF) << 8) | d[4]
    kdi = (d[5] << 4) | (d[6] >> 4)
    ti = ((d[6] & 0xF) << 8) | d[7]
    return (from_uint(pi, -r.p_max, r.p_max, 16), from_uint(vi, -r.v_max, r.v_max, 12),
            from_uint(kpi, 0.0, r.kp_max, 12), from_uint(kdi, 0.0, r.kd_max, 12),
            from_uint(ti, -r.t_max, r.t_max, 12))


def pack_reply(node_id: int, state: int, p: float, v: float, t: float, t_mos: float, t_rotor: float,
               r: MITRanges) -> bytes:
    pi = to_uint(p, -r.p_max, r.p_max, 16)
    vi = to_uint(v, -r.v_max, r.v_max, 12)
    ti = to_uint(t, -r.t_max, r.t_max, 12)
    return bytes([((state & 0xF) << 4) | (node_id & 0xF), pi >> 8, pi & 0xFF, vi >> 4,
                  ((vi & 0xF) << 4) | (ti >> 8), ti & 0xFF, int(min(max(t_mos, 0), 255)),
                  int(min(max(t_rotor, 0), 255))])


def unpack_reply(d: bytes, r: MITRanges) -> dict:
    pi = (d[1] << 8) | d[2]
    vi = (d[3] << 4) | (d[4] >> 4)
    ti = ((d[4] & 0xF) << 8) | d[5]
    return {"id": d[0] & 0xF, "state": d[0] >> 4, "position": from_uint(pi, -r.p_max, r.p_max, 16),
            "velocity": from_uint(vi, -r.v_max, r.v_max, 12), "torque": from_uint(ti, -r.t_max, r.t_max, 12),
            "t_mos": float(d[6]), "t_rotor": float(d[7])}
