"""Task geometry: the supports, the spindle (body and sliding head) and C-space limits.

Everything here follows ../shared/spec/task-geometry.md; the numbers come from a TOML
file under ``config/tasks/`` and nothing in the code assumes the reference values.

Configuration ``q = (y, z, theta, delta)``:
    y, z: body-frame origin in the task plane [m]
    theta: body rotation, counter-clockwise [rad], 0 = upright
    delta: head compression [m], 0 = fully extended
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from pbd.errors import ConfigError
from pbd.task.planar import segments_cross

PARTS = ("body", "head")


def rotation(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrices R(theta) [..., 2, 2] for angles theta [rad]."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty(theta.shape + (2, 2))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    return out


#: from this many rotated points on, rotate by components rather than with np.einsum (whose
#: per-element cost is about ten times theirs; below it, its smaller call overhead wins)
_COMPONENTS_FROM = 128


def rotate(r: np.ndarray, pts: np.ndarray, transpose: bool = False) -> np.ndarray:
    """R p (R^T p if ``transpose``) for rotations r (..., 2, 2) and points pts (..., m, 2)
    (broadcast), (..., m, 2): ``np.einsum("...ij,...mj->...mi", r, pts)`` (``"...ji,..."``),
    bit for bit. By components each coordinate is summed as einsum sums it, from 0:
    ``0 + r_i0 p_0 + r_i1 p_1`` (so that a zero keeps einsum's sign)."""
    pts = np.asarray(pts, dtype=float)
    shape = np.broadcast_shapes(r.shape[:-2], pts.shape[:-2]) + pts.shape[-2:]
    if int(np.prod(shape[:-1])) < _COMPONENTS_FROM:
        return np.einsum("...ji,...mj->...mi" if transpose else "...ij,...mj->...mi", r, pts)
    x, y = pts[..., 0], pts[..., 1]
    r = r[..., None, :, :]  # over the points
    a, b = (r[..., 0, 0], r[..., 1, 0]) if transpose else (r[..., 0, 0], r[..., 0, 1])
    c, d = (r[..., 0, 1], r[..., 1, 1]) if transpose else (r[..., 1, 0], r[..., 1, 1])
    out = np.empty(shape)
    out[..., 0] = 0.0 + a * x + b * y
    out[..., 1] = 0.0 + c * x + d * y
    return out


def rotation_derivative(theta: np.ndarray | float) -> np.ndarray:
    """dR/dtheta [..., 2, 2] [1/rad]."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty(theta.shape + (2, 2))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = -s, -c, c, -s
    return out


@dataclass(frozen=True, eq=False)
class Polygon:
    """A simple polygon, counter-clockwise.

    vertices: (n, 2) [m]; edge i runs from vertex i to vertex (i + 1) mod n.
    """

    vertices: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise ConfigError(f"polygon needs at least 3 points [y, z], got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ConfigError("polygon has a non-finite coordinate")
        object.__setattr__(self, "vertices", v)
        if self.signed_area <= 0:
            raise ConfigError("polygon is not counter-clockwise (or has zero area)")
        if np.any(self.edge_lengths <= 1e-9):
            raise ConfigError("polygon has a zero-length edge")
        cross = segments_cross(self.edge_starts, self.edge_ends, self.edge_starts, self.edge_ends)
        if cross.any():
            i, k = np.argwhere(cross)[0]
            raise ConfigError(f"polygon is not simple: edges e{i} and e{k} cross")

    @property
    def n(self) -> int:
        return len(self.vertices)

    @cached_property
    def signed_area(self) -> float:
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))

    @cached_property
    def edge_starts(self) -> np.ndarray:
        return self.vertices

    @cached_property
    def edge_ends(self) -> np.ndarray:
        return np.roll(self.vertices, -1, axis=0)

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        return np.linalg.norm(self.edge_ends - self.edge_starts, axis=1)

    @cached_property
    def edge_directions(self) -> np.ndarray:
        """Unit direction of each edge, (n, 2)."""
        return (self.edge_ends - self.edge_starts) / self.edge_lengths[:, None]

    @cached_property
    def normals(self) -> np.ndarray:
        """Outward unit normal of each edge, (n, 2): the direction rotated by -90 deg."""
        d = self.edge_directions
        return np.stack([d[:, 1], -d[:, 0]], axis=1)

    @cached_property
    def offsets(self) -> np.ndarray:
        """Line offset o of each edge, n . x = o on the edge line [m]."""
        return np.einsum("ij,ij->i", self.normals, self.edge_starts)

    @cached_property
    def convex_vertices(self) -> np.ndarray:
        """True where the interior angle at a vertex is below 180 degrees."""
        d_in = np.roll(self.edge_directions, 1, axis=0)
        d_out = self.edge_directions
        return (d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]) > 0

    @cached_property
    def centroid(self) -> np.ndarray:
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        a = self.signed_area
        return np.array([np.sum((x + np.roll(x, -1)) * cross), np.sum((y + np.roll(y, -1)) * cross)]) / (6 * a)


@dataclass(frozen=True, eq=False)
class Support:
    """A fixed support of the holder, in the task frame."""

    name: str
    polygon: Polygon
    rebate_floor: int | None = None
    sensor_origin: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass(frozen=True, eq=False)
class Head:
    """The spring-loaded head, in its own frame.

    origin: head-frame origin in the body frame at delta = 0 [m]
    axis: unit sliding direction in the body frame; compression moves the head by -delta * axis
    delta_max: full compression [m]
    """

    polygon: Polygon
    origin: np.ndarray
    axis: np.ndarray
    delta_max: float
    top_edge: int
    seat: str


@dataclass(frozen=True, eq=False)
class Body:
    polygon: Polygon
    base_edge: int
    seat: str


@dataclass(frozen=True)
class CadUncertainty:
    """How far the holder's CAD (the supports' polygons) may be from the holder as it is: the
    prior of the holder fit (pbd.learn.holder).

    placement_sd: one sigma of how the holder is mounted: (y [m], z [m], angle [rad])
    feature_sd [m]: one sigma of a support edge's position at its ends (manufacturing)
    part_feature_sd [m]: the same for the edges of the spindle's body and head
    max_edge_turn [rad]: largest one-sigma turn of a short edge. The supports are one
    machined part: their edges keep the CAD's angles to each other far better than the part is
    mounted (the placement's angle carries that), and what turns a short edge in a fit is the
    data of one or two drifting visits (at 0.2 deg, the four support edges of 130 and 240 mm
    that one or two demonstrations of a 100 Hz recording with 0.75 mm of tracker drift touched
    came out 0.24-0.30 deg off, each line's offset 2.4-3.3 mm off at the task origin; at
    0.05 deg every surface of that set is within 2 mm / 1 deg / 2 mm)
    """

    placement_sd: tuple[float, float, float] = (5e-3, 5e-3, float(np.deg2rad(2.0)))
    feature_sd: float = 1e-3
    part_feature_sd: float = 5e-4
    max_edge_turn: float = float(np.deg2rad(0.05))


@dataclass(frozen=True, eq=False)
class TaskGeometry:
    """The whole task: supports, body, head, C-space limits and metric.

    limits: (4, 2) lower/upper bounds of (y, z, theta, delta) [m, m, rad, m]
    theta_scale: metric weight of theta [m/rad]; delta_scale: weight of delta [m/m]
    contact_tolerance: distance under which a vertex touches an edge [m]
    cad: how well the supports' polygons are known (the holder fit's prior)
    """

    name: str
    supports: tuple[Support, ...]
    body: Body
    head: Head
    limits: np.ndarray
    theta_scale: float
    delta_scale: float
    contact_tolerance: float
    source: str = "<memory>"
    cad: CadUncertainty = CadUncertainty()

    def support(self, name: str) -> Support:
        for s in self.supports:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def support_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.supports)

    def part_polygon(self, part: str) -> Polygon:
        if part == "body":
            return self.body.polygon
        if part == "head":
            return self.head.polygon
        raise KeyError(part)

    @cached_property
    def parsed_labels(self) -> dict:
        """Contact and formation labels already parsed against this task (label -> the
        immutable result, :func:`pbd.task.contacts.parse_contact` and ``parse_formation``):
        the planner parses the same few labels thousands of times."""
        return {}

    @cached_property
    def metric_weights(self) -> np.ndarray:
        """Per-coordinate scale of the C-space metric, (4,)."""
        return np.array([1.0, 1.0, self.theta_scale, self.delta_scale])

    # --- kinematics -------------------------------------------------------------------------

    def head_offset(self, delta: np.ndarray | float) -> np.ndarray:
        """Head-frame origin in the body frame, (..., 2) [m], for compression delta [m]."""
        delta = np.asarray(delta, dtype=float)
        return self.head.origin - delta[..., None] * self.head.axis

    def to_task(self, q: np.ndarray, part: str, points: np.ndarray) -> np.ndarray:
        """Map points of a part's frame to the task plane.

        q: (..., 4) configurations; points: (m, 2) in the part's frame [m].
        Returns (..., m, 2) task-plane points [m].
        """
        q = np.asarray(q, dtype=float)
        pts = np.asarray(points, dtype=float)
        if part == "head":
            pts = self.head_offset(q[..., 3])[..., None, :] + pts
        elif part != "body":
            raise KeyError(part)
        r = rotation(q[..., 2])
        return q[..., None, :2] + rotate(r, pts)

    def to_part(self, q: np.ndarray, part: str, points: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_task`: task-plane points (m, 2) into the part's frame, (..., m, 2)."""
        q = np.asarray(q, dtype=float)
        r = rotation(q[..., 2])
        local = rotate(r, np.asarray(points, dtype=float) - q[..., None, :2], transpose=True)
        if part == "head":
            local = local - self.head_offset(q[..., 3])[..., None, :]
        elif part != "body":
            raise KeyError(part)
        return local

    def part_vertices(self, q: np.ndarray, part: str) -> np.ndarray:
        """A part's polygon vertices in the task plane, (..., n, 2) [m]."""
        return self.to_task(q, part, self.part_polygon(part).vertices)

    def distance(self, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
        """C-space distance [m] between configurations (broadcasting over leading axes)."""
        d = (np.asarray(q1, dtype=float) - np.asarray(q2, dtype=float)) * self.metric_weights
        return np.linalg.norm(d, axis=-1)

    def path_length(self, path: np.ndarray) -> float:
        """Length [m] of a polyline of configurations (n, 4) in the C-space metric."""
        path = np.asarray(path, dtype=float)
        if len(path) < 2:
            return 0.0
        return float(np.sum(self.distance(path[1:], path[:-1])))

    def within_limits(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return np.all((q >= self.limits[:, 0]) & (q <= self.limits[:, 1]), axis=-1)


# --- loading ----------------------------------------------------------------------------------


def _req(table: dict, key: str, where: str):
    if key not in table:
        raise ConfigError(f"{where}: missing key '{key}'")
    return table[key]


def _vec2(value, where: str) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{where}: expected two finite numbers, got {value!r}")
    return v


def _range(value, where: str) -> tuple[float, float]:
    lo, hi = _vec2(value, where)
    if not lo < hi:
        raise ConfigError(f"{where}: lower bound {lo} is not below upper bound {hi}")
    return float(lo), float(hi)


def _polygon(value, where: str) -> Polygon:
    try:
        return Polygon(np.asarray(value, dtype=float))
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: not a list of [y, z] points ({exc})") from None
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _edge_index(value, polygon: Polygon, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < polygon.n:
        raise ConfigError(f"{where}: edge index must be an integer in [0, {polygon.n - 1}], got {value!r}")
    return value


def geometry_from_dict(data: dict, source: str = "<memory>") -> TaskGeometry:
    """Build a :class:`TaskGeometry` from a parsed TOML table, checking every field."""
    name = str(data.get("task", {}).get("name", "spindle-assembly"))
    supports = []
    for i, s in enumerate(_req(data, "supports", source)):
        where = f"{source}: supports[{i}]"
        sname = str(_req(s, "name", where))
        if not sname.isidentifier() or sname in PARTS:
            raise ConfigError(f"{where}: support name {sname!r} must be an identifier other than {PARTS}")
        poly = _polygon(_req(s, "polygon", where), f"{where}.polygon")
        floor = s.get("rebate_floor")
        if floor is not None:
            floor = _edge_index(floor, poly, f"{where}.rebate_floor")
        sensor = _vec2(s.get("sensor_origin", poly.centroid), f"{where}.sensor_origin")
        supports.append(Support(sname, poly, floor, sensor))
    if len({s.name for s in supports}) != len(supports):
        raise ConfigError(f"{source}: support names are not unique")
    names = {s.name for s in supports}

    b = _req(data, "body", source)
    body_poly = _polygon(_req(b, "polygon", f"{source}: body"), f"{source}: body.polygon")
    body = Body(body_poly, _edge_index(b.get("base_edge", 0), body_poly, f"{source}: body.base_edge"),
                str(b.get("seat", supports[0].name)))
    h = _req(data, "head", source)
    head_poly = _polygon(_req(h, "polygon", f"{source}: head"), f"{source}: head.polygon")
    axis = _vec2(_req(h, "axis", f"{source}: head"), f"{source}: head.axis")
    if abs(np.linalg.norm(axis) - 1.0) > 1e-9:
        raise ConfigError(f"{source}: head.axis must be a unit vector, its norm is {np.linalg.norm(axis):.6g}")
    delta_max = float(_req(h, "delta_max", f"{source}: head"))
    if not delta_max > 0:
        raise ConfigError(f"{source}: head.delta_max must be positive, got {delta_max}")
    head = Head(head_poly, _vec2(_req(h, "origin", f"{source}: head"), f"{source}: head.origin"), axis,
                delta_max, _edge_index(h.get("top_edge", 2), head_poly, f"{source}: head.top_edge"),
                str(h.get("seat", supports[-1].name)))
    for part, seat in (("body", body.seat), ("head", head.seat)):
        if seat not in names:
            raise ConfigError(f"{source}: {part}.seat names no support: {seat!r}")

    lim = data.get("limits", {})
    limits = np.array([
        _range(lim.get("y", [-10.0, 10.0]), f"{source}: limits.y"),
        _range(lim.get("z", [-10.0, 10.0]), f"{source}: limits.z"),
        _range(lim.get("theta", [-np.pi, np.pi]), f"{source}: limits.theta"),
        (0.0, delta_max),
    ])
    metric = data.get("metric", {})
    theta_scale = float(metric.get("theta_scale", 0.1))
    delta_scale = float(metric.get("delta_scale", 1.0))
    tol = float(data.get("contact", {}).get("tolerance", 1e-4))
    if not (theta_scale > 0 and delta_scale > 0 and tol > 0):
        raise ConfigError(f"{source}: metric scales and contact.tolerance must be positive")
    return TaskGeometry(name, tuple(supports), body, head, limits, theta_scale, delta_scale, tol, source,
                        _cad(data.get("cad", {}), source))


def _positive(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{where}: expected a positive number, got {value!r}")
    return float(value)


def _cad(table: dict, source: str) -> CadUncertainty:
    """The [cad] table: placement_sd = [y m, z m, angle deg], feature_sd and part_feature_sd [m],
    max_edge_turn [deg]; every key optional, an unknown one an error."""
    default = CadUncertainty()
    known = {"placement_sd", "feature_sd", "part_feature_sd", "max_edge_turn"}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{source}: [cad] has unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    sd = default.placement_sd
    if "placement_sd" in table:
        raw = table["placement_sd"]
        if not isinstance(raw, list) or len(raw) != 3:
            raise ConfigError(f"{source}: cad.placement_sd: expected [y m, z m, angle deg], got {raw!r}")
        y, z, a = (_positive(v, f"{source}: cad.placement_sd") for v in raw)
        sd = (y, z, float(np.deg2rad(a)))
    return CadUncertainty(
        sd, _positive(table.get("feature_sd", default.feature_sd), f"{source}: cad.feature_sd"),
        _positive(table.get("part_feature_sd", default.part_feature_sd), f"{source}: cad.part_feature_sd"),
        float(np.deg2rad(_positive(table.get("max_edge_turn", np.rad2deg(default.max_edge_turn)),
                                   f"{source}: cad.max_edge_turn"))))


def load_task(path: str | Path) -> TaskGeometry:
    """Load a task TOML file (``config/tasks/*.toml``)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: task file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return geometry_from_dict(data, str(path))


def default_task_path() -> Path:
    """The embedded reference task (a copy of config/tasks/spindle.toml)."""
    return Path(__file__).resolve().parent.parent / "data" / "tasks" / "spindle.toml"


def load_default_task() -> TaskGeometry:
    return load_task(default_task_path())
