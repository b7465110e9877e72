"""Benchmark: 500 Hz streaming of 7 joints + gripper with the virtual drives in a separate
process, over a python-can-remote bridge on 127.0.0.1 (so drives and streamer do not share one
interpreter): the timing mode, on the wall clock (dry runs and tests use lockstep instead,
drivers.lockstep). Prints cycle jitter p50 / p99 / max, deadline misses, late replies (reads
whose feedback did not answer the cycle before, StreamResult.late_replies), command-to-feedback
latency, and the worst-case bus load the configuration needs on 1 Mbit/s classic CAN and on
CAN FD with a 5 Mbit/s data phase. Here the timing watchdogs measure (Streamer's
measure_timing: lost feedback and deadline misses are counted, the run goes on); in the
product they stop the motion.

    pip install python-can-remote && python tools/bench_streaming.py [--seconds 30] [--family mit]

The MIT-mode configuration runs as CAN FD frames (classic CAN at 500 Hz would need 108 % of
the bus, which the streamer refuses; CiA 402 through canopen sends classic frames only).
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 500.0  # [Hz] the streaming rate benchmarked


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def motion(names, rate: float, seconds: float, q0: np.ndarray):
    from pbd.io.trajectory import JointTrajectory

    t = np.arange(int(seconds * rate) + 1) / rate
    w = 2 * np.pi / 6.0
    ramp = np.clip(t / 2.0, 0, 1) * np.clip((seconds - t) / 2.0, 0, 1)  # in and out of motion
    s = ramp ** 3 * (10 - 15 * ramp + 6 * ramp ** 2)
    amp = np.r_[np.full(7, 0.2), 0.005]
    P = q0 + (s * np.sin(w * t))[:, None] * amp
    V = np.gradient(P, t, axis=0)
    return JointTrajectory(list(names), rate, t, P, V)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--family", default="mit", choices=["mit", "cia402"])
    p.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority of the streaming thread (0: off)")
    p.add_argument("--pin", action=argparse.BooleanOptionalAction, default=True,
                   help="give the streamer a core of its own (default on)")
    a = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from drivers.bus import BusConfig, cycle_load
    from drivers.config import load_drives_config
    from drivers.execute import execute
    from drivers.protocol import protocol_class

    src = ROOT / "config" / "drives" / f"panda_{a.family}.toml"
    cfg = load_drives_config(src)
    print("worst-case bus load of 7 joints + gripper at 500 Hz:")
    for fam in ("cia402", "mit"):
        c = load_drives_config(ROOT / "config" / "drives" / f"panda_{fam}.toml")
        classic = cycle_load(protocol_class(fam).cycle_frames(c), RATE_HZ, BusConfig(bitrate=1_000_000))
        fd_cfg = replace(c, bus=replace(c.bus, fd=True))
        fd_frames = [(n, True) for n, _ in protocol_class(fam).cycle_frames(fd_cfg)]
        fd = cycle_load(fd_frames, RATE_HZ, BusConfig(bitrate=1_000_000, fd=True, data_bitrate=5_000_000))
        print(f"  {fam:7s}: 1 Mbit/s classic CAN {100 * classic:5.1f} %   CAN FD 1/5 Mbit/s {100 * fd:5.1f} %")
    port = free_port()
    url = f"ws://127.0.0.1:{port}/"
    # The bridge: python-can-remote's server on 127.0.0.1, serving python-can's virtual bus (its
    # collector off and short lock slices too, as for the drives).
    bridge = ("import gc, sys; gc.disable(); sys.setswitchinterval(2e-4); "
              "sys.argv = ['can_remote', '-i', 'virtual', '-c', 'bench', '-H', '127.0.0.1', '-p', '%d', '-v']; "
              "from can_remote.__main__ import main; main()" % port)
    # With --pin, the bridge and the drives share the first core and the streamer has the last.
    cores = sorted(os.sched_getaffinity(0))
    pin = (lambda: os.sched_setaffinity(0, set(cores[:-1]))) if a.pin and len(cores) > 1 else None
    server = subprocess.Popen([sys.executable, "-c", bridge], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              preexec_fn=pin)
    drives = None
    try:
        time.sleep(1.0)
        fd = a.family == "mit"
        # The bridge (JSON over a websocket, three Python processes on this machine's cores) now
        # and then holds a reply back for several cycles, which a real bus does not: the
        # shipped watchdogs count those cycles here (measure_timing) and the run goes on.
        cfg = replace(cfg, bus=replace(cfg.bus, interface="remote", channel=url, fd=fd),
                      protocol=replace(cfg.protocol, rate_hz=RATE_HZ),
                      stream=replace(cfg.stream, realtime_priority=a.priority))
        ages = []
        q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02])
        drives = subprocess.Popen([sys.executable, "-m", "drivers.virtual", "--drives", str(src), "--interface", "remote",
                                   "--channel", url, *(["--fd"] if fd else []),
                                   "--positions", ",".join(map(str, q0))], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                                  preexec_fn=pin)
        if pin is not None:
            os.sched_setaffinity(0, {cores[-1]})
        assert drives.stdout.readline().strip() == "ready"
        traj = motion(cfg.names, RATE_HZ, a.seconds, q0)
        t0 = time.perf_counter()
        run = execute(traj, cfg, signals=False, hook=lambda k, st: ages.append(st.arm.read_state().age.max()),
                      measure_timing=True)
        wall = time.perf_counter() - t0
        res = run.result
        s = res.summary()
        late = res.lateness
        period = 1 / RATE_HZ
        print(f"{a.family} over python-can-remote (drives in another process), {a.seconds:g} s at 500 Hz "
              f"({len(res.t)} cycles, {wall:.1f} s wall): stop reason {s['stop_reason']}")
        print(f"cycle jitter: p50 {s['jitter_us']['p50']:.0f} us, p99 {s['jitter_us']['p99']:.0f} us, "
              f"max {s['jitter_us']['max']:.0f} us (target p99 <= 300 us)")
        print(f"deadline misses: {int((late > period).sum())} cycles late by more than one period, "
              f"{int((late > 2 * period).sum())} by more than two (target 0)")
        counted = ", ".join(f"{r.value} {n} cycles" for r, n in res.counted.items()) or "none"
        print(f"late replies: {res.late_replies()} of {(len(res.t) - 1) * len(cfg.joints)} reads; "
              f"the timing watchdogs would have stopped: {counted}")
        print(f"command-to-feedback latency: p50 {s['latency_ms']['p50']:.2f} ms, p99 {s['latency_ms']['p99']:.2f} ms; "
              f"max following error {np.nanmax(s['max_following_error']):.4f} rad")
        a3 = np.array(ages[5:])
        print(f"feedback older than 3 cycles in {int((a3 > 3 * period).sum())} of {len(a3)} cycles "
              f"(oldest {1e3 * a3.max():.1f} ms)")
        print(next((e for e in res.events if e.startswith("scheduling")), "scheduling: ?"))
        print(f"bus load: planned {100 * res.planned_load:.1f} % (worst case), frames sent and received "
              f"{100 * res.measured_load:.1f} %")
    finally:
        for proc in (drives, server):
            if proc is not None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()


if __name__ == "__main__":
    main()
