"""The task model against the mathematics of ../shared/spec/task-geometry.md.

Every check runs on both geometries (the reference one and the offset one) and, wherever
possible, against an oracle that does not go through the code under test: kinematics and
signed distances are recomputed here from the raw TOML numbers with explicit cos/sin and
cross products, and clearance is checked against shapely.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LinearRing, LineString, Point
from shapely.geometry import Polygon as ShapelyPolygon

from pbd.errors import ConfigError, LabelError
from pbd.task.clearance import clearance, polygon_pair
from pbd.task.contacts import (
    ContactCatalogue,
    PrimitiveContact,
    assembled_formation,
    formation_label,
    is_boundary,
    parse_contact,
    parse_formation,
    surface_phi,
)
from pbd.task.geometry import Polygon, TaskGeometry, geometry_from_dict, load_default_task

from conftest import REFERENCE_TASK_FILE, load_raw

FAST = settings(max_examples=200, deadline=None)
UNIT = st.floats(0.0, 1.0, allow_nan=False, allow_infinity=False)
PARTS = ("body", "head")


# --- the two geometries ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class Geo:
    name: str
    task: TaskGeometry
    raw: dict
    cat: ContactCatalogue
    assembled_q: np.ndarray  # an assembled configuration (for the reference: the spec's example)

    def __repr__(self) -> str:  # short ids in hypothesis reports
        return f"Geo({self.name})"


@pytest.fixture(scope="session", params=["reference", "offset"])
def geo(request) -> Geo:
    if request.param == "reference":
        t, raw = request.getfixturevalue("task"), request.getfixturevalue("raw_task")
        # task-geometry.md: "Assembled: ... e.g. q = (0.555, 0.213, 0, 0.005)".
        qa = np.array([0.555, 0.213, 0.0, 0.005])
    else:
        t, raw = request.getfixturevalue("offset_task"), request.getfixturevalue("raw_offset_task")
        # Bottom rebate y in [0.534, 0.578], floor z = 0.218; top rebate y in [0.549, 0.593],
        # ceiling z = 0.397. Body half-width 13 mm, head half-width 10 mm: y = 0.562 fits both;
        # 0.218 + 0.145 - delta + 0.038 = 0.397 gives delta = 0.004.
        qa = np.array([0.562, 0.218, 0.0, 0.004])
    return Geo(request.param, t, raw, ContactCatalogue(t), qa)


# --- oracles computed from the raw TOML data, not through pbd --------------------------------


def raw_support(raw: dict, name: str) -> dict:
    return next(s for s in raw["supports"] if s["name"] == name)


def raw_polygon(raw: dict, owner: str) -> np.ndarray:
    if owner in PARTS:
        return np.asarray(raw[owner]["polygon"], dtype=float)
    return np.asarray(raw_support(raw, owner)["polygon"], dtype=float)


def raw_edge(raw: dict, owner: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    poly = raw_polygon(raw, owner)
    return poly[k], poly[(k + 1) % len(poly)]


def raw_head(raw: dict) -> tuple[np.ndarray, np.ndarray, float]:
    h = raw["head"]
    return np.asarray(h["origin"], float), np.asarray(h["axis"], float), float(h["delta_max"])


def rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def own_to_task(raw: dict, q, part: str, pts) -> np.ndarray:
    """Spec kinematics, written out: body p -> (y,z) + R p; head h -> (y,z) + R (origin - delta axis + h).

    q: (4,) or (N, 4); pts: (m, 2). Returns (m, 2) or (N, m, 2).
    """
    q = np.asarray(q, dtype=float)
    pts = np.asarray(pts, dtype=float)
    Q = np.atleast_2d(q)
    u = np.broadcast_to(pts[:, 0], (len(Q), len(pts))).astype(float)
    v = np.broadcast_to(pts[:, 1], (len(Q), len(pts))).astype(float)
    if part == "head":
        origin, axis, _ = raw_head(raw)
        u = u + origin[0] - Q[:, 3:4] * axis[0]
        v = v + origin[1] - Q[:, 3:4] * axis[1]
    c, s = np.cos(Q[:, 2:3]), np.sin(Q[:, 2:3])
    out = np.stack([Q[:, 0:1] + c * u - s * v, Q[:, 1:2] + s * u + c * v], axis=-1)
    return out[0] if q.ndim == 1 else out


def cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_line_distance(x, a, b):
    """Signed distance of x from the line through a -> b, positive on the right of a -> b
    (the outside of a counter-clockwise polygon)."""
    d = b - a
    return cross(x - a, d) / np.linalg.norm(d, axis=-1)


def own_outward_normal(a, b):
    d = (b - a) / np.linalg.norm(b - a)
    return np.array([d[1], -d[0]])


def own_phi(raw: dict, c: PrimitiveContact, Q) -> np.ndarray:
    """phi from the geometry: VE in the task frame; EV as the support vertex's signed distance
    from the moved part edge's line, also in the task frame."""
    if c.type == "VE":
        p = raw_polygon(raw, c.part)[c.vertex]
        x = own_to_task(raw, Q, c.part, p[None])[..., 0, :]
        a, b = raw_edge(raw, c.support, c.edge)
        return signed_line_distance(x, a, b)
    xf = raw_polygon(raw, c.support)[c.vertex]
    a, b = raw_edge(raw, c.part, c.edge)
    ab = own_to_task(raw, Q, c.part, np.stack([a, b]))
    return signed_line_distance(xf, ab[..., 0, :], ab[..., 1, :])


def own_contacts(raw: dict) -> list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]]:
    """Every primitive contact from the raw data: (label, moving part, vertex, edge a, edge b),
    with 'where' coordinates: VE vertex in the part frame and edge in the task frame, EV
    vertex in the task frame and edge in the part frame."""
    out = []
    for part in PARTS:
        pp = raw_polygon(raw, part)
        for s in raw["supports"]:
            sp = np.asarray(s["polygon"], float)
            for i in range(len(pp)):
                for k in range(len(sp)):
                    out.append(("VE", f"{part}.v{i}/{s['name']}.e{k}", part, pp[i], sp[k], sp[(k + 1) % len(sp)]))
            for i in range(len(sp)):
                for k in range(len(pp)):
                    out.append(("EV", f"{s['name']}.v{i}/{part}.e{k}", part, sp[i], pp[k], pp[(k + 1) % len(pp)]))
    return out


def shapely_segment_distances(raw: dict, q) -> tuple[list[str], np.ndarray]:
    """Distance [m] of every contact's vertex from its edge *segment*, by shapely, in the task frame."""
    labels, pts, lines = [], [], []
    for ctype, label, part, vert, a, b in own_contacts(raw):
        labels.append(label)
        if ctype == "VE":
            pts.append(own_to_task(raw, q, part, vert[None])[0])
            lines.append(LineString([a, b]))
        else:
            pts.append(vert)
            lines.append(LineString(own_to_task(raw, q, part, np.stack([a, b]))))
    return labels, shapely.distance(shapely.points(np.array(pts)), np.array(lines, dtype=object))


def random_q(geo: Geo, rng: np.random.Generator, n: int) -> np.ndarray:
    """Configurations anywhere in a box around the holder (for smooth-function checks)."""
    dmax = raw_head(geo.raw)[2]
    return np.column_stack([rng.uniform(0.2, 0.8, n), rng.uniform(0.0, 0.6, n),
                            rng.uniform(-math.pi, math.pi, n), rng.uniform(0.0, dmax, n)])


def rebate_floor(raw: dict, seat: str) -> tuple[np.ndarray, np.ndarray]:
    s = raw_support(raw, seat)
    return raw_edge(raw, seat, s["rebate_floor"])


def near_support_q(geo: Geo, u) -> np.ndarray:
    """Map u in [0, 1]^4 to a configuration with the body base around the bottom rebate
    (so the head is around the top one): y within 30 mm of the rebate, z from 15 mm below
    to 25 mm above its floor, theta in [-0.8, 0.8], delta in [0, delta_max]."""
    u = np.asarray(u, dtype=float)
    a, b = rebate_floor(geo.raw, geo.raw["body"]["seat"])
    ylo, yhi = min(a[0], b[0]) - 0.03, max(a[0], b[0]) + 0.03
    zf = a[1]
    dmax = raw_head(geo.raw)[2]
    lo = np.array([ylo, zf - 0.015, -0.8, 0.0])
    hi = np.array([yhi, zf + 0.025, 0.8, dmax])
    return lo + u * (hi - lo)


def place(geo: Geo, c: PrimitiveContact, theta: float, delta: float, s: float, eps: float) -> np.ndarray:
    """A configuration that puts the contact's vertex at parameter s along its edge and eps [m]
    off the edge line on the edge's outward side (computed from the raw data)."""
    raw = geo.raw
    origin, axis, _ = raw_head(raw)
    p0 = origin - delta * axis if c.part == "head" else np.zeros(2)
    if c.type == "VE":
        a, b = raw_edge(raw, c.support, c.edge)
        x = a + s * (b - a) + eps * own_outward_normal(a, b)  # task frame
        p = raw_polygon(raw, c.part)[c.vertex]
        yz = x - rot(theta) @ (p0 + p)
    else:
        a, b = raw_edge(raw, c.part, c.edge)
        p = a + s * (b - a) + eps * own_outward_normal(a, b)  # part frame
        xf = raw_polygon(raw, c.support)[c.vertex]
        yz = xf - rot(theta) @ (p0 + p)
    return np.array([yz[0], yz[1], theta, delta])


def shapely_pair(A: np.ndarray, B: np.ndarray) -> tuple[float, float, float]:
    """(overlap area, distance, vertex depth) of two polygons by shapely."""
    pa, pb = ShapelyPolygon(A), ShapelyPolygon(B)
    area = pa.intersection(pb).area
    dist = pa.distance(pb)
    depth = 0.0
    for verts, other in ((A, pb), (B, pa)):
        for v in verts:
            pt = Point(v)
            if other.contains(pt):  # strictly inside
                depth = max(depth, other.exterior.distance(pt))
    return area, dist, depth


# --- 0. the config is what the spec describes -------------------------------------------------

SPEC_POLYGONS = {
    "bottom": [(0.300, 0.100), (0.700, 0.100), (0.700, 0.223), (0.570, 0.223),
               (0.570, 0.213), (0.540, 0.213), (0.540, 0.223), (0.300, 0.223)],
    "top": [(0.300, 0.373), (0.540, 0.373), (0.540, 0.383), (0.570, 0.383),
            (0.570, 0.373), (0.700, 0.373), (0.700, 0.500), (0.300, 0.500)],
    "body": [(-0.011, 0.000), (0.011, 0.000), (0.011, 0.140), (-0.011, 0.140)],
    "head": [(-0.009, 0.000), (0.009, 0.000), (0.009, 0.035), (-0.009, 0.035)],
}


def test_reference_config_is_the_spec_table(task):
    for s in ("bottom", "top"):
        np.testing.assert_array_equal(task.support(s).polygon.vertices, SPEC_POLYGONS[s])
    np.testing.assert_array_equal(task.body.polygon.vertices, SPEC_POLYGONS["body"])
    np.testing.assert_array_equal(task.head.polygon.vertices, SPEC_POLYGONS["head"])
    np.testing.assert_array_equal(task.head.origin, [0.0, 0.140])
    np.testing.assert_array_equal(task.head.axis, [0.0, 1.0])
    assert task.head.delta_max == 0.028
    # 150 mm gap, spindle 175 mm extended, 147 mm compressed
    gap = task.support("top").polygon.vertices[0, 1] - task.support("bottom").polygon.vertices[7, 1]
    assert gap == pytest.approx(0.150, abs=1e-12)
    length = task.head.origin[1] + task.head.polygon.vertices[:, 1].max()
    assert length == pytest.approx(0.175, abs=1e-12)
    assert length - task.head.delta_max == pytest.approx(0.147, abs=1e-12)


def test_embedded_default_task_is_the_reference(task):
    d = load_default_task()
    for s in task.support_names:
        np.testing.assert_array_equal(d.support(s).polygon.vertices, task.support(s).polygon.vertices)
    np.testing.assert_array_equal(d.body.polygon.vertices, task.body.polygon.vertices)
    np.testing.assert_array_equal(d.head.polygon.vertices, task.head.polygon.vertices)


def test_the_task_files_shipped_with_the_package_are_the_repositorys_byte_for_byte():
    from pbd.sim.variants import TASK_DIR

    repo = Path(__file__).resolve().parent.parent / "config" / "tasks"
    shipped = sorted(TASK_DIR.glob("*.toml"))
    assert {p.name for p in shipped} >= {"spindle.toml", "spindle_offset_narrow.toml"}
    for p in shipped:
        assert p.read_bytes() == (repo / p.name).read_bytes(), p.name


def test_loader_keeps_raw_numbers(geo):
    raw, t = geo.raw, geo.task
    for s in raw["supports"]:
        np.testing.assert_array_equal(t.support(s["name"]).polygon.vertices, s["polygon"])
    for part in PARTS:
        np.testing.assert_array_equal(t.part_polygon(part).vertices, raw[part]["polygon"])
    origin, axis, dmax = raw_head(raw)
    np.testing.assert_array_equal(t.head.origin, origin)
    np.testing.assert_array_equal(t.head.axis, axis)
    assert t.head.delta_max == dmax


def test_rebate_features_are_floor_and_walls(geo):
    """Floor/ceiling and walls of both rebates, with outward normals checked by shapely
    containment (independent of the normal formula): the bottom floor faces up, the top
    ceiling faces down, the walls face into the pocket."""
    raw = geo.raw
    for seat, expected_floor_normal in ((raw["body"]["seat"], (0.0, 1.0)), (raw["head"]["seat"], (0.0, -1.0))):
        sup = geo.task.support(seat)
        k = sup.rebate_floor
        a, b = raw_edge(raw, seat, k)
        assert a[1] == b[1], "rebate floor/ceiling is horizontal"
        np.testing.assert_allclose(sup.polygon.normals[k], expected_floor_normal, atol=1e-15)
        solid = ShapelyPolygon(raw_polygon(raw, seat))
        mid = 0.5 * (a + b)
        assert not solid.contains(Point(mid + 1e-6 * np.asarray(expected_floor_normal)))
        assert solid.contains(Point(mid - 1e-6 * np.asarray(expected_floor_normal)))
        # walls either side point into the pocket, i.e. towards the floor's midpoint
        for w in ((k - 1) % sup.polygon.n, (k + 1) % sup.polygon.n):
            wa, wb = raw_edge(raw, seat, w)
            assert wa[0] == wb[0], "rebate wall is vertical"
            n = sup.polygon.normals[w]
            assert np.sign(n[0]) == np.sign(mid[0] - wa[0])


# --- 1. kinematics ----------------------------------------------------------------------------

COORD = st.floats(-1.0, 1.0, allow_nan=False)
ANGLE = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
LOCAL = st.floats(-0.2, 0.2, allow_nan=False)


@FAST
@given(y=COORD, z=COORD, theta=ANGLE, du=UNIT, pu=LOCAL, pv=LOCAL)
def test_kinematics_match_spec(geo, y, z, theta, du, pu, pv):
    t, raw = geo.task, geo.raw
    origin, axis, dmax = raw_head(raw)
    delta = du * dmax
    q = np.array([y, z, theta, delta])
    p = np.array([pu, pv])
    c, s = math.cos(theta), math.sin(theta)
    # body point: (y, z) + R p, written out
    body_expected = np.array([y + c * pu - s * pv, z + s * pu + c * pv])
    np.testing.assert_allclose(t.to_task(q, "body", p[None])[0], body_expected, rtol=0, atol=1e-14)
    # head point: (y, z) + R (origin - delta axis + h)
    hb = origin - delta * axis + p
    head_expected = np.array([y + c * hb[0] - s * hb[1], z + s * hb[0] + c * hb[1]])
    np.testing.assert_allclose(t.to_task(q, "head", p[None])[0], head_expected, rtol=0, atol=1e-14)
    # to_part inverts to_task, both ways, for both parts
    for part in PARTS:
        x = t.to_task(q, part, p[None])
        np.testing.assert_allclose(t.to_part(q, part, x)[0], p, rtol=0, atol=1e-14)
        xt = np.array([[y + pv, z - pu]])  # an arbitrary task point
        np.testing.assert_allclose(t.to_task(q, part, t.to_part(q, part, xt))[0], xt[0], rtol=0, atol=1e-14)


def test_kinematics_fixed_values(geo):
    t = geo.task
    origin, axis, _ = raw_head(geo.raw)
    # theta > 0 is counter-clockwise: at +90 deg the body's u axis points along +z
    q = np.array([0.4, 0.3, math.pi / 2, 0.0])
    np.testing.assert_allclose(t.to_task(q, "body", [[0.01, 0.0]])[0], [0.4, 0.31], atol=1e-15)
    np.testing.assert_allclose(t.to_task(q, "body", [[0.0, 0.01]])[0], [0.39, 0.3], atol=1e-15)
    # theta = 0 is upright: the head origin sits at (y, z) + origin - delta axis; compression
    # moves the head back along the axis
    for delta in (0.0, 0.01):
        q = np.array([0.5, 0.2, 0.0, delta])
        np.testing.assert_allclose(t.to_task(q, "head", [[0.0, 0.0]])[0],
                                   [0.5 + origin[0] - delta * axis[0], 0.2 + origin[1] - delta * axis[1]],
                                   atol=1e-15)


def test_kinematics_batch_equals_single(geo):
    rng = np.random.default_rng(1)
    Q = random_q(geo, rng, 25)
    for part in PARTS:
        pts = raw_polygon(geo.raw, part)
        batch = geo.task.part_vertices(Q, part)
        assert batch.shape == (25, len(pts), 2)
        np.testing.assert_allclose(batch, own_to_task(geo.raw, Q, part, pts), rtol=0, atol=1e-14)
        for i, q in enumerate(Q):
            np.testing.assert_allclose(geo.task.to_task(q, part, pts), batch[i], rtol=0, atol=1e-15)
        back = geo.task.to_part(Q, part, batch)  # batched points
        np.testing.assert_allclose(back, np.broadcast_to(pts, back.shape), rtol=0, atol=1e-14)


# --- 2. primitive contacts: phi and its gradient ---------------------------------------------


def test_catalogue_is_complete(geo):
    labels = [c.label for c in geo.cat.contacts]
    assert len(set(labels)) == len(labels)
    assert set(labels) == {lab for _, lab, *_ in own_contacts(geo.raw)}
    assert {(c.type, c.part) for c in geo.cat.contacts} == {(t, p) for t in ("VE", "EV") for p in PARTS}
    for c in geo.cat.contacts:
        if c.type == "VE":
            assert c.label == f"{c.part}.v{c.vertex}/{c.support}.e{c.edge}"
        else:
            assert c.label == f"{c.support}.v{c.vertex}/{c.part}.e{c.edge}"


def test_phi_equals_geometry_all_contacts(geo):
    rng = np.random.default_rng(2)
    Q = random_q(geo, rng, 40)
    for c in geo.cat.contacts:
        got = c.phi(geo.task, Q)
        assert got.shape == (40,)
        np.testing.assert_allclose(got, own_phi(geo.raw, c, Q), rtol=0, atol=1e-13, err_msg=c.label)


def test_gradient_matches_finite_differences_all_contacts(geo):
    rng = np.random.default_rng(3)
    Q = random_q(geo, rng, 40)
    h = 1e-6
    for c in geo.cat.contacts:
        grad = c.gradient(geo.task, Q)
        assert grad.shape == (40, 4)
        fd = np.empty_like(grad)
        for j in range(4):
            dq = np.zeros(4)
            dq[j] = h
            fd[:, j] = (own_phi(geo.raw, c, Q + dq) - own_phi(geo.raw, c, Q - dq)) / (2 * h)
        np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-7, err_msg=c.label)
        # a signed distance: unit gradient in (y, z)
        np.testing.assert_allclose(np.linalg.norm(grad[:, :2], axis=1), 1.0, atol=1e-12, err_msg=c.label)
        # the body does not depend on delta
        if c.part == "body":
            np.testing.assert_array_equal(grad[:, 3], 0.0)


@st.composite
def contact_and_q(draw):
    return draw(st.integers(0, 10_000)), draw(st.tuples(UNIT, UNIT, UNIT, UNIT))


@FAST
@given(data=contact_and_q())
def test_phi_and_gradient_property(geo, data):
    """Random contact, random q: phi against shapely (magnitude from the distance to the
    extended edge line, sign from the orientation of (edge start, edge end, vertex)), and
    the gradient against central differences of phi itself."""
    idx, u = data
    c = geo.cat.contacts[idx % len(geo.cat)]
    dmax = raw_head(geo.raw)[2]
    q = np.array([0.2 + 0.6 * u[0], 0.6 * u[1], -math.pi + 2 * math.pi * u[2], dmax * u[3]])
    raw = geo.raw
    if c.type == "VE":
        x = own_to_task(raw, q, c.part, raw_polygon(raw, c.part)[c.vertex][None])[0]
        a, b = raw_edge(raw, c.support, c.edge)
    else:
        x = raw_polygon(raw, c.support)[c.vertex]
        a, b = own_to_task(raw, q, c.part, np.stack(raw_edge(raw, c.part, c.edge)))
    d = (b - a) / np.linalg.norm(b - a)
    line = LineString([a - 10.0 * d, b + 10.0 * d])  # the edge's line, 10 m either way
    phi = float(c.phi(geo.task, q))
    assert abs(abs(phi) - line.distance(Point(x))) < 1e-11
    if abs(phi) > 1e-9:
        right_of_edge = not LinearRing([a, b, x]).is_ccw  # clockwise triangle: x right of a->b
        assert (phi > 0) == right_of_edge
    h = 1e-6
    grad = c.gradient(geo.task, q)
    for j in range(4):
        dq = np.zeros(4)
        dq[j] = h
        fd = (float(c.phi(geo.task, q + dq)) - float(c.phi(geo.task, q - dq))) / (2 * h)
        assert abs(grad[j] - fd) < 1e-7, (c.label, j, grad[j], fd)


# --- 3. truth parameters ----------------------------------------------------------------------


def test_truth_params(geo):
    raw, t = geo.raw, geo.task
    rng = np.random.default_rng(4)
    Q = random_q(geo, rng, 20)
    for c in geo.cat.contacts:
        p = c.truth_params(t)
        assert set(p) == {"b", "c", "d", "e", "f"}
        if c.type == "VE":  # vertex in the moving frame, normal/offset of the support edge (task frame)
            vert = raw_polygon(raw, c.part)[c.vertex]
            owner = c.support
            a, b = raw_edge(raw, c.support, c.edge)
        else:  # support vertex in the task frame, normal/offset of the part edge (moving frame)
            vert = raw_polygon(raw, c.support)[c.vertex]
            owner = c.part
            a, b = raw_edge(raw, c.part, c.edge)
        assert (p["c"], p["d"]) == (vert[0], vert[1])
        n = np.array([p["e"], p["f"]])
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-15)
        assert abs(n @ (b - a)) < 1e-15  # normal to the edge
        # outward: just off the edge midpoint along n is outside the owner, against n inside
        solid = ShapelyPolygon(raw_polygon(raw, owner))
        mid = 0.5 * (a + b)
        assert not solid.contains(Point(mid + 1e-6 * n)), c.label
        assert solid.contains(Point(mid - 1e-6 * n)), c.label
        # the line n . x = b passes through both ends of the edge
        assert n @ a == pytest.approx(p["b"], abs=1e-15)
        assert n @ b == pytest.approx(p["b"], abs=1e-15)
        np.testing.assert_allclose(surface_phi(c.type, c.part, p, Q, t), c.phi(t, Q), rtol=0, atol=1e-15)


# --- 4. constructed contact configurations ----------------------------------------------------


def _phi0(geo: Geo, q, labels):
    for lab in labels:
        c = parse_contact(lab, geo.task)
        assert abs(float(c.phi(geo.task, q))) < 1e-12, (lab, float(c.phi(geo.task, q)))


def _no_penetration(geo: Geo, q):
    assert clearance(geo.task, q).min_signed[0] > -1e-12


def test_assembled(geo):
    t = geo.task
    expected = "body.v0/bottom.e4+body.v1/bottom.e4+head.v2/top.e2+head.v3/top.e2"
    # the spec: body base on the bottom rebate floor, head top against the top rebate ceiling
    assert assembled_formation(t) == parse_formation(expected, t)
    assert formation_label(assembled_formation(t)) == expected
    q = geo.assembled_q
    assert t.within_limits(q)
    _phi0(geo, q, expected.split("+"))
    assert geo.cat.formation(q) == expected
    _no_penetration(geo, q)


def test_body_base_flat_on_floor(geo):
    raw = geo.raw
    a, b = rebate_floor(raw, raw["body"]["seat"])
    base = raw["body"]["base_edge"]
    body = raw_polygon(raw, "body")
    pa, pb = body[base], body[(base + 1) % len(body)]
    mid_floor, mid_base = 0.5 * (a + b), 0.5 * (pa + pb)
    dmax = raw_head(raw)[2]
    q = np.array([mid_floor[0] - mid_base[0], mid_floor[1] - mid_base[1], 0.0, dmax])
    expected = "body.v0/bottom.e4+body.v1/bottom.e4"
    _phi0(geo, q, expected.split("+"))
    assert geo.cat.formation(q) == expected
    _no_penetration(geo, q)
    # exactly touching (theta = 0: no rounding in z): interiors do not meet, distance 0
    cl = clearance(geo.task, q)
    j = cl.pairs.index(("body", raw["body"]["seat"]))
    assert not cl.overlap[0, j] and cl.distance[0, j] == 0.0
    # lift by 1 mm: both phi become +1 mm (free side positive) and the formation is free
    lifted = q + [0, 0.001, 0, 0]
    for lab in expected.split("+"):
        assert float(parse_contact(lab, geo.task).phi(geo.task, lifted)) == pytest.approx(0.001, abs=1e-12)
    assert geo.cat.formation(lifted) == "free"


def test_tilted_body_vertex0_on_floor(geo):
    raw = geo.raw
    a, b = rebate_floor(raw, raw["body"]["seat"])
    theta = 0.15  # top leans left; vertex 0 is the lowest point
    x0 = np.array([min(a[0], b[0]) + 0.005, a[1]])
    body = raw_polygon(raw, "body")
    yz = x0 - rot(theta) @ body[0]
    q = np.array([yz[0], yz[1], theta, raw_head(raw)[2]])
    _phi0(geo, q, ["body.v0/bottom.e4"])
    assert geo.cat.formation(q) == "body.v0/bottom.e4"
    _no_penetration(geo, q)
    width = body[1, 0] - body[0, 0]
    v1 = parse_contact("body.v1/bottom.e4", geo.task)
    assert float(v1.phi(geo.task, q)) == pytest.approx(width * math.sin(theta), abs=1e-12)


def test_support_corner_on_body_edge(geo):
    """The bottom rebate's left mouth corner (bottom.v6) on the body's left edge (body.e3)."""
    raw = geo.raw
    corner = raw_polygon(raw, "bottom")[6]
    body = raw_polygon(raw, "body")
    v3, v0 = body[3], body[0]  # edge e3 runs v3 -> v0
    theta, s0 = 0.1, 0.006
    pc = v0 + s0 * (v3 - v0) / np.linalg.norm(v3 - v0)  # 6 mm up the left edge
    yz = corner - rot(theta) @ pc
    q = np.array([yz[0], yz[1], theta, raw_head(raw)[2]])
    _phi0(geo, q, ["bottom.v6/body.e3"])
    assert geo.cat.formation(q) == "bottom.v6/body.e3"
    _no_penetration(geo, q)
    # moving the body 1 mm to the right takes the edge away from the corner: phi = +cos(theta) mm
    c = parse_contact("bottom.v6/body.e3", geo.task)
    assert float(c.phi(geo.task, q + [0.001, 0, 0, 0])) == pytest.approx(0.001 * math.cos(theta), abs=1e-12)
    assert float(c.phi(geo.task, q - [0.001, 0, 0, 0])) == pytest.approx(-0.001 * math.cos(theta), abs=1e-12)


def test_body_edge_against_bottom_wall(geo):
    """Body upright, its right edge flush with the bottom rebate's right wall (bottom.e3),
    base 5 mm above the floor: body.v1 on the wall and the wall's top corner bottom.v3 on
    the body's right edge. The numbers are exact in floating point, so this is exact
    touching: clearance must say not overlapping, distance 0 (a vertex on the boundary is
    not inside)."""
    raw = geo.raw
    bottom, body = raw_polygon(raw, "bottom"), raw_polygon(raw, "body")
    w3, w4 = bottom[3], bottom[4]  # wall e3 runs v3 -> v4 (down)
    y = w3[0] - body[1, 0]
    assert y + body[1, 0] == w3[0]
    q = np.array([y, 0.5 * (w3[1] + w4[1]), 0.0, raw_head(raw)[2]])
    expected = "body.v1/bottom.e3+bottom.v3/body.e1"
    _phi0(geo, q, expected.split("+"))
    assert geo.cat.formation(q) == expected
    cl = clearance(geo.task, q)
    j = cl.pairs.index(("body", "bottom"))
    assert not cl.overlap[0, j] and cl.distance[0, j] == 0.0
    _no_penetration(geo, q)


def test_head_edge_against_top_wall(geo):
    """Head upright, its left edge flush with the top rebate's left wall (top.e1): the head's
    vertex 3 on the wall and the wall's lower corner top.v1 on the head's left edge."""
    raw = geo.raw
    top = raw_polygon(raw, "top")
    c1, c2 = top[1], top[2]  # wall e1 runs v1 -> v2
    head = raw_polygon(raw, "head")
    origin, axis, dmax = raw_head(raw)
    delta = 0.9 * dmax
    y = c1[0] - (origin[0] + head[3, 0])
    z = 0.5 * (c1[1] + c2[1]) - (origin[1] - delta + head[3, 1])
    q = np.array([y, z, 0.0, delta])
    expected = "head.v3/top.e1+top.v1/head.e3"
    _phi0(geo, q, expected.split("+"))
    assert geo.cat.formation(q) == expected
    _no_penetration(geo, q)


def test_free_configuration(geo):
    q = np.array([0.1, 0.3, 0.0, 0.0])
    assert geo.cat.formation(q) == "free"
    assert formation_label([]) == "free"
    assert parse_formation("free", geo.task) == frozenset()


@st.composite
def placements(draw):
    return (draw(st.integers(0, 10_000)), draw(st.floats(-math.pi, math.pi)), draw(UNIT), draw(UNIT),
            draw(st.floats(-3e-4, 3e-4)))


@FAST
@given(data=placements())
def test_placed_contact_phi_and_formation(geo, data):
    """Put a chosen vertex at s along a chosen edge, eps off its line (outward positive):
    phi == eps, and the formation equals the set of contacts whose vertex is within the
    tolerance of its edge segment, computed with shapely in the task frame."""
    idx, theta, s, du, eps = data
    c = geo.cat.contacts[idx % len(geo.cat)]
    delta = du * raw_head(geo.raw)[2]
    q = place(geo, c, theta, delta, s, eps)
    assert abs(float(c.phi(geo.task, q)) - eps) < 1e-12
    if eps == 0.0:
        _phi0(geo, q, [c.label])
    tol = geo.task.contact_tolerance
    labels, dist = shapely_segment_distances(geo.raw, q)
    if np.any(np.abs(dist - tol) < 1e-9):
        return  # on the tolerance boundary: either answer is right
    expected = "+".join(sorted(lab for lab, d in zip(labels, dist) if d <= tol)) or "free"
    got = geo.cat.formation(q)
    assert got == expected
    if abs(eps) < tol - 1e-9:
        assert c.label in got.split("+")
    # segment distances agree with shapely (catalogue order vs own order by label)
    by_label = dict(zip(labels, dist))
    mine = geo.cat.segment_distances(q)
    np.testing.assert_allclose(mine, [by_label[lab] for lab in geo.cat.labels], rtol=0, atol=1e-12)


def test_formations_batch_equals_single(geo):
    rng = np.random.default_rng(5)
    contacts = geo.cat.contacts
    Q = np.array([place(geo, contacts[rng.integers(len(contacts))], rng.uniform(-1, 1),
                        rng.uniform(0, geo.task.head.delta_max), rng.uniform(0, 1), rng.uniform(-2e-4, 2e-4))
                  for _ in range(60)])
    batch = geo.cat.formations(Q)
    assert batch == [geo.cat.formation(q) for q in Q]
    assert any(f != "free" for f in batch)


# --- 5. clearance against shapely -------------------------------------------------------------


@FAST
@given(u=st.tuples(UNIT, UNIT, UNIT, UNIT))
def test_clearance_matches_shapely(geo, u):
    q = near_support_q(geo, u)
    cl = clearance(geo.task, q)
    expected_pairs = tuple((p, s["name"]) for p in PARTS for s in geo.raw["supports"])
    assert cl.pairs == expected_pairs
    for j, (part, sname) in enumerate(cl.pairs):
        A = own_to_task(geo.raw, q, part, raw_polygon(geo.raw, part))
        B = raw_polygon(geo.raw, sname)
        area, dist, depth = shapely_pair(A, B)
        if dist < 1e-9 and area < 1e-9:
            continue  # touching (measure zero): either answer is right
        overlapping = area > 1e-12
        assert bool(cl.overlap[0, j]) == overlapping, (part, sname, q, area, dist)
        if overlapping:
            assert abs(cl.depth[0, j] - depth) < 1e-9, (part, sname, q, cl.depth[0, j], depth)
            assert cl.signed[0, j] == -cl.depth[0, j]
        else:
            assert abs(cl.distance[0, j] - dist) < 1e-9, (part, sname, q, cl.distance[0, j], dist)
            assert cl.signed[0, j] == cl.distance[0, j]


def test_clearance_batch_and_sampler(geo):
    """Vectorised clearance equals per-configuration clearance and shapely on a seeded batch,
    and the near-support sampler really produces both overlapping and separated cases."""
    rng = np.random.default_rng(6)
    Q = np.array([near_support_q(geo, rng.uniform(0, 1, 4)) for _ in range(150)])
    cl = clearance(geo.task, Q)
    n_pairs = len(cl.pairs)
    assert cl.overlap.shape == cl.distance.shape == cl.depth.shape == (150, n_pairs)
    counts = {"overlap": 0, "free": 0}
    for i, q in enumerate(Q):
        one = clearance(geo.task, q)
        np.testing.assert_array_equal(one.overlap[0], cl.overlap[i])
        np.testing.assert_allclose(one.signed[0], cl.signed[i], rtol=0, atol=1e-15)
        for j, (part, sname) in enumerate(cl.pairs):
            A = own_to_task(geo.raw, q, part, raw_polygon(geo.raw, part))
            area, dist, depth = shapely_pair(A, raw_polygon(geo.raw, sname))
            if dist < 1e-9 and area < 1e-9:
                continue
            assert bool(cl.overlap[i, j]) == (area > 1e-12)
            if area > 1e-12:
                counts["overlap"] += 1
                assert abs(cl.depth[i, j] - depth) < 1e-9
            else:
                counts["free"] += 1
                assert abs(cl.distance[i, j] - dist) < 1e-9
    assert counts["overlap"] >= 30 and counts["free"] >= 30, counts
    # min_signed / max_depth summaries
    np.testing.assert_array_equal(cl.min_signed, cl.signed.min(axis=1))
    np.testing.assert_array_equal(cl.max_depth, np.where(cl.overlap, cl.depth, 0).max(axis=1))
    # polygon_pair broadcasts a batch of polygons against one polygon
    verts = geo.task.part_vertices(Q, "body")
    sup = geo.task.support("bottom").polygon.vertices
    ov, di, de = polygon_pair(verts, sup)
    for i in range(0, 150, 15):
        o1, d1, p1 = polygon_pair(verts[i], sup)
        assert bool(o1) == bool(ov[i]) and d1 == pytest.approx(di[i], abs=1e-15) and p1 == pytest.approx(de[i], abs=1e-15)


def test_polygon_pair_hand_cases():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    # 0.5 apart
    o, d, _ = polygon_pair(square + [1.5, 0.0], square)
    assert not o and d == pytest.approx(0.5)
    # a corner pushed 0.1 into a face (diamond): depth 0.1
    diamond = np.array([[0.0, -0.5], [0.5, 0.0], [0.0, 0.5], [-0.5, 0.0]]) + [1.4, 0.5]
    o, _, p = polygon_pair(diamond, square)
    assert o and p == pytest.approx(0.1)
    # a cross: overlap with no vertex inside either polygon, depth 0 by definition
    bar_h = np.array([[-1.0, 0.4], [2.0, 0.4], [2.0, 0.6], [-1.0, 0.6]])
    bar_v = np.array([[0.4, -1.0], [0.6, -1.0], [0.6, 2.0], [0.4, 2.0]])
    o, _, p = polygon_pair(bar_h, bar_v)
    assert o and p == 0.0
    # containment, in both orders: the small square's corners are 1 deep in the big one
    big = 3.0 * square - 1.0
    for first, second in ((big, square), (square, big)):
        o, _, p = polygon_pair(first, second)
        assert o and p == pytest.approx(1.0)


# --- 6. labels --------------------------------------------------------------------------------


def test_parse_every_contact_label(geo):
    for c in geo.cat.contacts:
        assert parse_contact(c.label, geo.task) == c


@FAST
@given(idx=st.lists(st.integers(0, 10_000), max_size=6), perm=st.randoms(use_true_random=False))
def test_formation_label_round_trip(geo, idx, perm):
    contacts = [geo.cat.contacts[i % len(geo.cat)] for i in idx]
    label = formation_label(contacts)
    expected = "+".join(sorted({c.label for c in contacts})) or "free"
    assert label == expected
    parsed = parse_formation(label, geo.task)
    assert parsed == frozenset(contacts)
    assert formation_label(parsed) == label
    # the primitive set does not depend on the order the primitives are written in
    if contacts:
        parts = sorted({c.label for c in contacts})
        perm.shuffle(parts)
        assert parse_formation("+".join(parts), geo.task) == frozenset(contacts)


def test_is_boundary(geo):
    a = parse_formation("body.v0/bottom.e4", geo.task)
    b = parse_formation("body.v0/bottom.e4+body.v1/bottom.e4", geo.task)
    assert is_boundary(b, a) and not is_boundary(a, b) and not is_boundary(a, a)
    assert is_boundary(a, frozenset())


@pytest.mark.parametrize("label", [
    "body.v9/bottom.e4",      # the body has 4 vertices
    "body.v0/bottom.e8",      # the bottom support has 8 edges
    "top.v8/head.e0",         # the top support has 8 vertices
    "top.v0/head.e4",         # the head has 4 edges
    "body.v0/middle.e4",      # no such support
    "middle.v0/body.e0",
    "bottom.e4/body.v0",      # edge first
    "body.e0/bottom.v4",
    "body.v0/bottom.v4",      # vertex on vertex
    "bottom.v0/top.e1",       # two supports
    "body.v0/head.e1",        # two parts
    "body.v0",                # not a pair
    "body.v0/bottom.e4/top.e1",
    "body.x0/bottom.e4",
    "",
])
def test_bad_contact_labels(geo, label):
    with pytest.raises(LabelError):
        parse_contact(label, geo.task)


@pytest.mark.parametrize("label", [
    "",
    "body.v0/bottom.e4+body.v0/bottom.e4",  # listed twice
    "body.v0/bottom.e4+",                   # empty primitive
    "free+body.v0/bottom.e4",
    "body.v0/bottom.e4+body.v9/bottom.e4",
    "body.v0/bottom.e4+bottom.v0/top.e1",
])
def test_bad_formation_labels(geo, label):
    with pytest.raises(LabelError):
        parse_formation(label, geo.task)


# --- 7. config validation ---------------------------------------------------------------------


@pytest.fixture()
def raw_ref() -> dict:
    return load_raw(REFERENCE_TASK_FILE)


def test_unmodified_dict_loads(raw_ref):
    t = geometry_from_dict(copy.deepcopy(raw_ref))
    assert t.support_names == ("bottom", "top")


@pytest.mark.parametrize("where", ["body", "head", "support0", "support1"])
def test_clockwise_polygon_rejected(raw_ref, where):
    data = copy.deepcopy(raw_ref)
    if where in PARTS:
        data[where]["polygon"] = data[where]["polygon"][::-1]
    else:
        s = data["supports"][int(where[-1])]
        s["polygon"] = s["polygon"][::-1]
    with pytest.raises(ConfigError):
        geometry_from_dict(data)


@pytest.mark.parametrize("axis", [[0.0, 2.0], [0.0, 0.9], [0.6, 0.6], [0.0, 0.0]])
def test_non_unit_head_axis_rejected(raw_ref, axis):
    data = copy.deepcopy(raw_ref)
    data["head"]["axis"] = axis
    with pytest.raises(ConfigError):
        geometry_from_dict(data)


def test_other_unit_axis_accepted(raw_ref):
    data = copy.deepcopy(raw_ref)
    data["head"]["axis"] = [0.6, 0.8]
    t = geometry_from_dict(data)
    q = np.array([0.5, 0.2, 0.3, 0.01])
    np.testing.assert_allclose(t.to_task(q, "head", [[0.0, 0.0]])[0],
                               own_to_task(data, q, "head", [[0.0, 0.0]])[0], atol=1e-15)


@pytest.mark.parametrize("label", ["body.v01/bottom.e4", "body.v\u0663/bottom.e4", "body.v0/bottom.e04"])
def test_non_canonical_numbers_rejected(task, label):
    with pytest.raises(LabelError):
        parse_contact(label, task)


def test_self_intersecting_polygon_rejected():
    with pytest.raises(ConfigError, match="not simple"):
        Polygon(np.array([(0, 0), (4, 0), (4, 2), (2, -1), (0, 2)], dtype=float))


def test_bool_edge_index_rejected(raw_ref):
    data = copy.deepcopy(raw_ref)
    data["body"]["base_edge"] = True
    with pytest.raises(ConfigError):
        geometry_from_dict(data)
