"""A tracker export written from a demonstration (for the teaching tests): the columns of
pbd.teach.tracker's default mapping, lengths, angles and times scaled into the export's units."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from pbd.task.geometry import rotation


def write_export(demo, task, path: Path, length=1e3, angle=180 / math.pi, time_scale=1e3, with_force=True):
    q = demo.q
    R = rotation(q[:, 2])
    head = q[:, :2] + R @ task.head.origin - q[:, 3:4] * (R @ task.head.axis)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        cols = ["time", "body_y", "body_z", "body_theta", "head_y", "head_z", "label"]
        if with_force:
            cols.append("f_bottom_z")
        w.writerow(cols)
        for k in range(len(demo)):
            row = [demo.t[k] * time_scale, q[k, 0] * length, q[k, 1] * length, q[k, 2] * angle,
                   head[k, 0] * length, head[k, 1] * length, demo.label[k]]
            if with_force:
                row.append(demo.wrench["f_bottom_z"][k])
            w.writerow(row)
