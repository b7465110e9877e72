"""The bus layer: python-can buses by interface name, and what a cycle costs on the wire.

``open_bus`` hands the interface name straight to python-can (``virtual``, ``socketcan``,
``pcan``, ``remote`` ... whatever python-can has an entry point for), so no backend is imported
until it is asked for. ``InstrumentedBus`` wraps any bus: every frame sent or received goes to
the listeners given (e.g. a candump log writer) and is counted, for the measured bus load.

Frame lengths are the worst case with bit stuffing: classic CAN (Davis, Burns, Bril and Lukkien,
"Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised", 2007)
``8n + 47 + floor((34 + 8n - 1) / 4)`` bits for 11-bit identifiers (``8n + 67 + floor((54 + 8n
- 1) / 4)`` for 29-bit); CAN FD counts the arbitration phase at the nominal bitrate and the data
phase (with the fixed stuff bits of the CRC field) at the data bitrate when the bitrate switch is
used.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import can

from drivers.errors import BusOpenError

log = logging.getLogger(__name__)


FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
MIN_ELAPSED = 1e-9  # [s] the measured load of a bus just opened is not a division by zero


@dataclass(frozen=True)
class BusConfig:
    """interface: a python-can interface name; channel; bitrate [bit/s] (nominal); fd: CAN FD;
    data_bitrate [bit/s] of the FD data phase; max_load: the share of the bus a configuration
    may need at most (the streamer refuses more)."""

    interface: str = "virtual"
    channel: str = "pbd"
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int = 5_000_000
    max_load: float = 0.8


def open_bus(cfg: BusConfig, **extra) -> can.BusABC:
    """A python-can bus for cfg (the interface is looked up by name by python-can itself)."""
    kwargs = {"bitrate": cfg.bitrate}
    if cfg.fd:
        kwargs.update(fd=True, data_bitrate=cfg.data_bitrate)
    kwargs.update(extra)
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = " (this kernel has no SocketCAN)" if cfg.interface == "socketcan" and getattr(exc, "errno", None) == 97 else ""
        raise BusOpenError(f"cannot open the {cfg.interface} bus '{cfg.channel}'{hint}: {exc}") from None


def fd_length(n: int) -> int:
    """The CAN FD payload length that carries n bytes (0-8, 12, 16, 20, 24, 32, 48, 64)."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"{n} bytes do not fit one CAN FD frame")


def frame_time(n: int, cfg: BusConfig, fd_frame: bool = False, extended: bool = False) -> float:
    """Worst-case time on the wire [s] of one frame with n data bytes (stuff bits included)."""
    if not fd_frame:
        if extended:
            bits = 8 * n + 67 + (54 + 8 * n - 1) // 4
        else:
            bits = 8 * n + 47 + (34 + 8 * n - 1) // 4
        return bits / cfg.bitrate
    n = fd_length(n)
    # Arbitration phase (nominal rate): SOF, identifier, RRS, IDE, FDF, res, BRS and their
    # stuff bits; then ACK slot and delimiter, EOF and intermission.
    arb = (1 + (29 if extended else 11) + 5)
    arb += (arb - 1) // 4
    tail = 2 + 7 + 3
    # Data phase (data rate): ESI, DLC, data with dynamic stuffing, stuff count, CRC with a fixed
    # stuff bit every 4 bits, CRC delimiter.
    crc = 17 if n <= 16 else 21
    dyn = 1 + 4 + 8 * n
    data = dyn + (dyn - 1) // 4 + 4 + crc + (4 + crc + 3) // 4 + 1
    return arb / cfg.bitrate + tail / cfg.bitrate + data / cfg.data_bitrate


def cycle_load(frames: list[tuple[int, bool]], rate_hz: float, cfg: BusConfig) -> float:
    """Share of the bus [0..] that one cycle of frames [(data bytes, is FD frame)] at rate_hz needs."""
    return rate_hz * sum(frame_time(n, cfg, fd) for n, fd in frames)


class InstrumentedBus(can.BusABC):
    """A bus that passes every frame on to listeners (logs) and counts the wire time used.

    inner: the bus that carries the frames; listeners: callables or can.Listener objects that
    receive each sent and received can.Message (sent ones get channel "tx"); clock: what the
    load is a share of (its now() [s]; default the wall clock; in lockstep virtual time)."""

    def __init__(self, inner: can.BusABC, config: BusConfig, listeners=(), clock=None):
        self.inner, self.config = inner, config
        self._now = clock.now if clock is not None else time.monotonic
        self.listeners = list(listeners)
        self._lock = threading.Lock()
        self.wire_time = 0.0
        self.frames_sent = self.frames_received = 0
        self.error_frames = 0
        self.opened = self._now()
        super().__init__(channel=getattr(inner, "channel_info", "inner"))
        self.channel_info = f"instrumented {inner.channel_info}"

    def _note(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            t = 0.0
        else:
            t = frame_time(len(msg.data), self.config, msg.is_fd, msg.is_extended_id)
        with self._lock:
            self.wire_time += t
            for listener in self.listeners:
                listener(msg) if callable(listener) and not isinstance(listener, can.Listener) \
                    else listener.on_message_received(msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)
        if msg.timestamp == 0.0:
            msg.timestamp = time.time()
        msg.is_rx = False
        self.frames_sent += 1
        self._note(msg)

    def _recv_internal(self, timeout):
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.frames_received += 1
            self._note(msg)
        return msg, False

    @property
    def state(self):
        return self.inner.state

    def measured_load(self) -> float:
        """Wire time used since the bus was opened, as a share of the elapsed time."""
        return self.wire_time / max(self._now() - self.opened, MIN_ELAPSED)

    def shutdown(self) -> None:
        """Only this wrapper: the inner bus belongs to whoever opened it."""
        super().shutdown()
