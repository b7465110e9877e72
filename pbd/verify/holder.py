"""Where the holder really is: placement errors drawn around the holder a verification trusts.

A placement (dy [m], dz [m], angle [rad]) turns every support (its polygon and sensor origin)
by ``angle`` counter-clockwise about a pivot (the centre of the seat rebate's floor unless the
error says otherwise: a holder fit's uncertainty is about its own reference point) and then
moves it by (dy, dz): how a holder mounted off its CAD differs (as pbd.sim.variants.Placement misplaces a
CAD). The spindle is not moved. Draws are seeded: the same seed gives the same placements.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pbd.errors import InputError
from pbd.task.geometry import Polygon, TaskGeometry, rotation

DISTRIBUTIONS = ("uniform", "gaussian")


@dataclass(frozen=True)
class HolderError:
    """How far the holder may be from where it is trusted to be: position [m] (y and z each) and
    angle [rad]; uniform: within +-position and +-angle; gaussian: one sigma each; pivot: the
    point [m] the angle turns about (None: the centre of the seat rebate's floor)."""

    position: float
    angle: float
    distribution: str = "uniform"
    pivot: tuple[float, float] | None = None

    def __post_init__(self):
        if self.distribution not in DISTRIBUTIONS:
            raise InputError(f"holder error distribution {self.distribution!r} is none of {', '.join(DISTRIBUTIONS)}")
        if not (np.isfinite(self.position) and np.isfinite(self.angle) and self.position >= 0 and self.angle >= 0):
            raise InputError(f"holder error ({self.position}, {self.angle}) must be two finite numbers >= 0")

    def describe(self) -> str:
        mm, deg = 1e3 * self.position, float(np.degrees(self.angle))
        if self.distribution == "uniform":
            return f"uniform within +-{mm:g} mm in y and z and +-{deg:g} deg"
        return f"Gaussian, one sigma {mm:g} mm in y and z and {deg:g} deg"

    def draw(self, n: int, seed: int) -> np.ndarray:
        """n placements (n, 3): dy [m], dz [m], angle [rad]."""
        rng = np.random.default_rng(seed)
        scale = np.array([self.position, self.position, self.angle])
        unit = rng.uniform(-1.0, 1.0, (n, 3)) if self.distribution == "uniform" else rng.standard_normal((n, 3))
        return unit * scale


def parse_holder_error(text: str, distribution: str = "uniform") -> HolderError:
    """``MM,DEG`` (millimetres, degrees) as a HolderError; an InputError saying why otherwise."""
    parts = text.split(",")
    try:
        mm, deg = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"--holder-error {text!r}: expected MM,DEG (two numbers, e.g. 1,0.5)") from None
    return HolderError(mm * 1e-3, float(np.radians(deg)), distribution)


def seat_floor_centre(task: TaskGeometry) -> np.ndarray:
    """The centre of the seat rebate's floor edge [m]: the point placements turn about."""
    sup = task.support(task.body.seat)
    if sup.rebate_floor is None:
        raise InputError(f"{task.source}: the seat support '{sup.name}' names no rebate_floor edge to place it about")
    poly = sup.polygon.vertices
    k = sup.rebate_floor
    return 0.5 * (poly[k] + poly[(k + 1) % len(poly)])


def placed(task: TaskGeometry, placement, pivot=None) -> TaskGeometry:
    """The task with its supports at a placement (dy, dz, angle) from where they are, turned
    about pivot [m] (None: :func:`seat_floor_centre`)."""
    dy, dz, angle = (float(v) for v in placement)
    if dy == dz == angle == 0.0:
        return task
    pivot = seat_floor_centre(task) if pivot is None else np.asarray(pivot, dtype=float)
    r, shift = rotation(angle), np.array([dy, dz])

    def move(points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=float) - pivot) @ r.T + pivot + shift

    supports = tuple(replace(s, polygon=Polygon(move(s.polygon.vertices)), sensor_origin=move(s.sensor_origin))
                     for s in task.supports)
    return replace(task, supports=supports)
