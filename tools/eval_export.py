"""Export a ``pbd run`` directory as a ROS 2 bag and check it against its sources.

Method: pbd.io.rosbag.write_bag (rosbags) writes RUN/trajectory.csv, RUN/plan.json and the
execution log RUN/execute/ into one MCAP file; the file is read back with another library
(mcap with mcap_ros2's decoder) and compared with the CSVs, parsed here with numpy: topics,
message counts, the largest position and velocity difference of the commanded joint states from
trajectory.csv and of the measured ones from joints.csv [rad or m], and the largest stamp error
from t [ns]. Units: rad, m, s, ns.

Usage: .venv/bin/python tools/eval_export.py RUN_DIR OUT.mcap
"""

from __future__ import annotations

import argparse
import logging
from collections import defaultdict
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pbd.io.rosbag import write_bag

log = logging.getLogger("eval_export")


def read_back(path: Path) -> dict:
    """topic -> (schema name, [(log time [ns], decoded message)])."""
    out = defaultdict(lambda: ["", []])
    with path.open("rb") as fh:
        for schema, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(log_time_order=True):
            out[channel.topic][0] = schema.name
            out[channel.topic][1].append((message.log_time, decoded))
    return out


def csv_columns(path: Path) -> tuple[list[str], np.ndarray]:
    return path.read_text().split("\n", 1)[0].split(","), np.genfromtxt(path, delimiter=",", skip_header=1)


def differences(topics: dict, run: Path) -> dict:
    """Largest |bag - CSV| of positions, velocities [rad or m] and stamps [ns]."""
    head, traj = csv_columns(run / "trajectory.csv")
    n = (len(head) - 1) // 2
    cmd = topics["/pbd/joint_states/commanded"][1]
    head_l, logged = csv_columns(run / "execute" / "joints.csv")
    meas_cols = [head_l.index(f"{j}.meas") for j in head[1:1 + n]]
    meas = topics["/pbd/joint_states/measured"][1]
    return {
        "commanded position": np.max(np.abs(np.array([m.position for _, m in cmd]) - traj[:, 1:1 + n])),
        "commanded velocity": np.max(np.abs(np.array([m.velocity for _, m in cmd]) - traj[:, 1 + n:])),
        "commanded stamp [ns]": np.max(np.abs(np.array([k for k, _ in cmd]) - traj[:, 0] * 1e9)),
        "measured position": np.nanmax(np.abs(np.array([m.position for _, m in meas]) - logged[:, meas_cols])),
        "measured stamp [ns]": np.max(np.abs(np.array([k for k, _ in meas]) - (logged[:, 0] - logged[0, 0]) * 1e9)),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a pbd run output directory")
    p.add_argument("bag", type=Path, help="the bag to write (must not exist)")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    summary = write_bag(args.run / "trajectory.csv", args.bag, args.run / "plan.json", args.run / "execute")
    topics = read_back(args.bag)
    log.info("read back with mcap + mcap_ros2: %d topics", len(topics))
    for topic, (kind, msgs) in topics.items():
        log.info("  %-30s %-38s %5d (written %d)", topic, kind, len(msgs), summary.topics[topic][1])
    for what, value in differences(topics, args.run).items():
        log.info("max |bag - CSV| %-22s %.3g", what, value)


if __name__ == "__main__":
    main()
