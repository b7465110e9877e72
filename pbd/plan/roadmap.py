"""Path level: denoising on one C-surface with a roadmap of likely-free regions (section 4
of Chen & Zelinsky).

On the C-surface S of a formation (the intersection of its primitive C-surfaces; all of
C-space for ``free``):

1. boundary C-surfaces are the visited formations whose primitive sets strictly contain S's;
   their demonstrated points, projected onto them, are the clean boundary segments;
2. the bounded region is where the boundary inequalities (each extra primitive's phi) show
   a sign pattern that demonstrated points on S actually show, by at least eps (an
   inequality that no demonstrated point clears by eps tells no side from the other: the
   region is held to the band of it the demonstrated points showed);
3. likely-free points: from a random clean boundary point R, a point Q on S at a random
   distance dst in (0, md] (a random tangent direction, then projected onto S), kept only
   inside the bounded region;
4. interior chains: the demonstrated points of S's segments projected onto S, joined where
   two chains come within mcd_d, and where one comes back within mcd_d of itself after going
   more than ``RETURN_FACTOR`` x mcd_d along itself (a loop, a back-and-forth, a
   hesitation: the teacher showed both ends free, as for two chains);
5. graph K: likely-free pairs closer than mcd_l whose straight line stays in the bounded
   region (L), the interior chains (D), and interior-to-likely-free links within mcd_l;
   the derived path is the least-cost path in K (C-space metric).

Where the model knows a boundary surface's position only to a few millimetres (its parameter
covariance, :meth:`pbd.learn.model.ModelSurface.position_sd`), ``clearance`` gives the
distance [m] to keep from it at each configuration (the planner's: three sigma where that
exceeds its tolerance, else none): likely-free points and straight links must clear it by
that much on whichever side they are, so the shortest path does not hug a surface the data
do not place.

Neighbour searches use k-d trees and the line checks are vectorised; the shortest path is
scipy's Dijkstra on a sparse graph.

:func:`build_roadmap` runs these steps in turn, one function each: 1 and 2
:func:`_boundary_inequalities` and :func:`_bounded_region` (a :class:`Region`), 3
:func:`_likely_free`, 4 :func:`_interior_chains`, :func:`_join_distance`, :func:`_chain_edges`
and :func:`_join_edges`, 5 :func:`_link_edges` and :func:`_edge_graph`; then
:meth:`Roadmap.shortest` searches it. The settings (:class:`RoadmapSettings`) travel with the
roadmap, its ``info`` holds what the build found.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from pbd.plan.csurface import CSurface
from pbd.plan.smoothing import smooth_track
from pbd.task.geometry import TaskGeometry


#: a chain comes back to itself where two of its points within mcd_d are more than this
#: many mcd_d apart along it
RETURN_FACTOR = 3.0
#: [m, C-space metric] path lengths are compared at this resolution: ways that agree to it are a
#: tie, broken by the graph's order rather than by round-off (a seated state's surface is a curve
#: with many equally long ways along it, and another BLAS kernel picked another one)
LENGTH_RESOLUTION = 1e-9


def _quantised(lengths: np.ndarray) -> np.ndarray:
    """Edge lengths [m] as whole multiples of LENGTH_RESOLUTION, none zero (a zero is no edge)."""
    return np.maximum(np.round(lengths / LENGTH_RESOLUTION), 1.0) * LENGTH_RESOLUTION


@dataclass(frozen=True)
class RoadmapSettings:
    """The paper's rules, each overridable.

    samples: likely-free candidates drawn per boundary formation
    md_factor: md = md_factor x the clean boundary segment's length
    eps_factor: eps = eps_factor x the boundary surface's RMSE
    mcd_l_factor: mcd_l = mcd_l_factor x the mean md
    mcd_d: interior join distance [m] (None: the largest step between successive interior points)
    line_checks: points checked along each straight edge
    neighbours: most roadmap neighbours of a node (nearest within mcd_l)
    extent_margin [m]: how far beyond the touched stretch of an edge a contact may be assumed
    to continue (a C-surface's equation holds on the whole line, the edge ends somewhere)
    """

    samples: int = 600
    extent_margin: float = 1e-3
    md_factor: float = 3.0
    eps_factor: float = 3.0
    mcd_l_factor: float = 0.05
    mcd_d: float | None = None
    line_checks: int = 4
    neighbours: int = 16


@dataclass
class Boundary:
    """A boundary formation of S: its label, its C-surface and its clean points (the
    demonstrated points projected onto it, in order, one array per visit)."""

    label: str
    surface: CSurface
    clean: list[np.ndarray]


@dataclass(frozen=True, eq=False)
class Region:
    """The bounded region of one C-surface S: where likely-free points and straight links may lie.

    extra: the boundary inequalities (contact, params, eps [m]); patterns: the sign patterns
    (tuples of -1 / +1) of them that the demonstrated points of S show; bands: uninformative
    inequality index -> (lo, hi) of its phi [m]; extent: (m, 2) touched stretch [m] of each of
    S's contacts' edges (None: S has no contact); clearance: inequality index -> q (N, 4) ->
    (N,) distance [m] to keep from it.
    """

    task: TaskGeometry
    surface: CSurface
    extra: list
    patterns: set
    bands: dict
    extent: np.ndarray | None
    clearance: dict

    def inside(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inside a valid bounded subregion by at least eps and each contact within the touched
        stretch of its edge, for q (N, 4): (N,) booleans, and the boundary inequalities' values
        phi (N, k) [m] that the clearance test needs."""
        q = np.atleast_2d(q)
        phi = _phis(self.task, self.extra, q)
        return _valid_phi(self.extra, self.patterns, phi, self.bands) & self.within_extent(q), phi

    def within_extent(self, q: np.ndarray) -> np.ndarray:
        """(N,) whether each q (N, 4) has every contact of S within the stretch [m] of its edge
        that was touched (all True without contacts or extent)."""
        if self.extent is None or not len(self.surface.contacts):
            return np.ones(len(np.atleast_2d(q)), dtype=bool)
        u = self.surface.along(q)
        return np.all((u >= self.extent[:, 0]) & (u <= self.extent[:, 1]), axis=1)


@dataclass
class Roadmap:
    """The roadmap of one C-surface, reusable for several start/goal pairs.

    settings: the rules it was built with (line_checks is used again for each start and
    goal's links); info: what the build found (counts, distances [m]), results only.
    """

    task: TaskGeometry
    surface: CSurface
    nodes: np.ndarray  # (N, 4)
    kind: np.ndarray  # 0 interior, 1 likely-free
    graph: coo_matrix | None  # symmetric sparse matrix of edge lengths [m]
    extra: list  # boundary primitives (contact, params, eps)
    patterns: set
    mcd_l: float
    info: dict = field(default_factory=dict)
    extent: np.ndarray | None = None  # (m, 2) touched stretch of each contact's edge [m]
    bands: dict = field(default_factory=dict)  # uninformative boundary inequality -> (lo, hi) of phi [m]
    clearance: dict = field(default_factory=dict)  # boundary inequality index -> q (N, 4) -> distance to keep [m]
    settings: RoadmapSettings = field(default_factory=RoadmapSettings)
    _search: tuple | None = field(default=None, init=False, repr=False, compare=False)  # (graph, its search CSR)

    @property
    def region(self) -> Region:
        """The bounded region the roadmap's nodes and links lie in."""
        return Region(self.task, self.surface, self.extra, self.patterns, self.bands, self.extent, self.clearance)

    def valid(self, q: np.ndarray) -> np.ndarray:
        """Inside a valid bounded subregion by at least eps, clear of every uncertain boundary
        by the distance asked (``clearance``), and each contact within the stretch of its edge
        that was touched (vectorised over q (N, 4))."""
        ok, phi = self.inside(q)
        return _clear_phi(self.clearance, phi, np.atleast_2d(q), ok)

    def inside(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`valid` but for the clearance from uncertain boundaries: (N,) booleans, and
        the boundary inequalities' values phi (N, k) [m] that test needs."""
        return self.region.inside(q)

    def within_extent(self, q: np.ndarray) -> np.ndarray:
        """(N,) whether each q (N, 4) has every contact within the touched stretch [m] of its edge."""
        return self.region.within_extent(q)

    @cached_property
    def tree(self) -> cKDTree:
        """k-d tree of the nodes in the metric's scaled coordinates."""
        return cKDTree(self.nodes * self.task.metric_weights)

    def _candidates(self, q: np.ndarray) -> np.ndarray:
        """Nodes near a free point q (4,): within three times mcd_l [m], else its three nearest."""
        w = self.task.metric_weights
        idx = np.array(self.tree.query_ball_point(q * w, max(self.mcd_l, 1e-9) * 3), dtype=int)
        if len(idx) == 0:
            _, i = self.tree.query(q * w, k=min(3, len(self.nodes)))
            idx = np.atleast_1d(i)
        return idx

    def _connect(self, *qs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """For each free point q (4,): the nodes it can be joined to (straight line inside the
        region; the lines of all the points checked at once) and the costs [m]."""
        near = [self._candidates(q) for q in qs]
        ok = _lines_valid(self.region, np.vstack([np.repeat(q[None], len(i), 0) for q, i in zip(qs, near)]),
                          self.nodes[np.concatenate(near)], self.settings.line_checks)
        inner = np.flatnonzero(self.kind == 0)
        out = []
        for q, idx, good in zip(qs, near, np.split(ok, np.cumsum([len(i) for i in near])[:-1])):
            idx = idx[good]
            # a via point is where a demonstrated chain arrives at or leaves the surface: it is
            # joined to the nearest demonstrated (interior) point as the demonstration was
            if len(inner):
                nearest = inner[np.argmin(self.task.distance(self.nodes[inner], q))]
                idx = np.union1d(idx, [nearest]).astype(int)
            out.append((idx, self.task.distance(self.nodes[idx], q)))
        return out

    def search_graph(self) -> csr_matrix:
        """The graph's quantised edge lengths [m] as a CSR matrix with two more rows and columns
        (n: the start, n + 1: the goal, no edges yet), made once per graph: every search adds
        its start's and goal's edges to it."""
        if self._search is None or self._search[0] is not self.graph:
            n, gg = len(self.nodes), self.graph
            self._search = (gg, coo_matrix((_quantised(gg.data), (gg.row, gg.col)), shape=(n + 2, n + 2)).tocsr())
        return self._search[1]

    def shortest(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
        """Least-cost path (K, 4) from start to goal (each (4,)) through the roadmap, in the
        C-space metric [m] (None if not connected)."""
        n = len(self.nodes)
        (si, sc), (gi, gc) = self._connect(start, goal)
        if len(si) == 0 or len(gi) == 0:
            return None
        # the start's and goal's edges are in rows and columns of their own: added to the
        # graph's matrix they give the matrix of all the edges at once, entry for entry
        full = self.search_graph() + _end_edges(n, si, sc, gi, gc)
        dist, pred = dijkstra(full, directed=False, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            return None
        return np.vstack([start if i == n else goal if i == n + 1 else self.nodes[i]
                          for i in _walk_back(pred, n, n + 1)])


def _end_edges(n: int, si: np.ndarray, sc: np.ndarray, gi: np.ndarray, gc: np.ndarray) -> csr_matrix:
    """The start's (node n) and goal's (node n + 1) edges to nodes si and gi, of lengths sc and
    gc [m], quantised, as a symmetric (n + 2, n + 2) CSR matrix."""
    rows = np.r_[np.full(len(si), n), si, np.full(len(gi), n + 1), gi]
    cols = np.r_[si, np.full(len(si), n), gi, np.full(len(gi), n + 1)]
    vals = np.r_[sc, sc, gc, gc]
    return coo_matrix((_quantised(vals), (rows, cols)), shape=(n + 2, n + 2)).tocsr()


def _walk_back(pred: np.ndarray, source: int, target: int) -> list[int]:
    """The node indices from source to target along a shortest-path tree's predecessors."""
    path = [target]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def _phis(task: TaskGeometry, extra: list, q: np.ndarray) -> np.ndarray:
    """(N, k) values [m] of the boundary inequalities (each extra primitive's phi) at q, all in
    one evaluation of their stacked equations (CSurface)."""
    q = np.atleast_2d(q)
    if not extra:
        return np.zeros((len(q), 0))
    return CSurface(task, tuple(c for c, _, _ in extra), tuple(p for _, p, _ in extra)).phi(q)


def _signs(extra: list, phi: np.ndarray) -> np.ndarray:
    """(N, k) signs of the boundary inequalities from their values: +1 / -1 beyond eps, 0 within."""
    eps = np.array([e for _, _, e in extra])
    return np.where(phi > eps, 1, np.where(phi < -eps, -1, 0)).astype(int)


def _codes(signs: np.ndarray) -> np.ndarray:
    """Each row of signs (-1, 0, +1) as one integer (base 3), so that sets of sign patterns
    compare as arrays."""
    return (signs + 1) @ (3 ** np.arange(signs.shape[1], dtype=np.int64))


def _valid_phi(extra: list, patterns: set, phi: np.ndarray,
               bands: dict[int, tuple[float, float]] | None = None) -> np.ndarray:
    """Inside a valid bounded subregion, from the boundary inequalities' values phi (N, k) [m]:
    every informative inequality beyond eps with a sign pattern the demonstrations show, and
    every uninformative one (``bands``: index -> the range of phi [m] the demonstrated points
    showed) within its band."""
    pat = _signs(extra, phi)
    if pat.shape[1] == 0:
        return np.ones(len(pat), dtype=bool)
    ok = np.ones(len(pat), dtype=bool)
    if bands:
        for j, (lo, hi) in bands.items():
            ok &= (phi[:, j] >= lo) & (phi[:, j] <= hi)
        pat[:, list(bands)] = 1  # the band is the test for these
    strict = np.all(pat != 0, axis=1)
    known = _codes(np.array(sorted(patterns), dtype=int).reshape(-1, pat.shape[1])) if patterns else np.zeros(0)
    return ok & strict & np.isin(_codes(pat), known)


def _clear_phi(clearance: dict[int, Callable[[np.ndarray], np.ndarray]], phi: np.ndarray,
               q: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Whether each q (N, 4) is at least the asked distance [m] from every boundary inequality
    that has one (``clearance``: index into ``extra`` -> q -> (N,) distance), on either side,
    from their values phi (N, k) [m]; where: (N,) booleans, the points still in question
    (False stays False: the distances, a model surface's position SD over the points, are
    asked for only of the points that have passed every test so far)."""
    ok = np.ones(len(q), dtype=bool) if where is None else np.array(where, dtype=bool)
    for j, need in clearance.items():
        idx = np.flatnonzero(ok)
        if not len(idx):
            break
        ok[idx] = np.abs(phi[idx, j]) >= need(q[idx])
    return ok


def _lines_valid(region: Region, a: np.ndarray, b: np.ndarray, line_checks: int) -> np.ndarray:
    """Whether the straight lines a -> b (each (M, 4)) stay in the bounded region (checked
    at ``line_checks`` points along each, projected onto S, and clear of uncertain boundaries
    by the distance [m] asked)."""
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    t = np.linspace(0, 1, line_checks + 2)[1:-1, None, None]
    mid, conv = region.surface.project((a + t * (b - a)).reshape(-1, 4))  # every check point at once
    inside, phi = region.inside(mid)
    ok = (conv & inside).reshape(len(t), len(a))
    # the clearance (the costly test) only on the points of lines that pass everything else
    ok &= ok.all(axis=0)
    return _clear_phi(region.clearance, phi, mid, ok.ravel()).reshape(len(t), len(a)).all(axis=0)


def _tangent_directions(jac: np.ndarray, w: np.ndarray, rng: np.random.Generator,
                        hold_delta: bool = False) -> np.ndarray:
    """A random unit tangent direction of S at each of k points, in the metric's scaled
    coordinates: jac (k, m, 4) are the constraint gradients there (batched SVD).

    hold_delta: keep the head compression as it is (no head contact: the spring, not the
    robot, sets it, and a roadmap wandering in delta is motion for nothing).
    """
    k = len(jac)
    g = rng.normal(size=(k, 4))
    if hold_delta:
        jac = np.concatenate([jac, np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]) * w, (k, 1, 4))], axis=1)
    if jac.shape[1] == 0:
        return g / np.linalg.norm(g, axis=1, keepdims=True)
    _, sv, vt = np.linalg.svd(jac / w, full_matrices=True)
    rank = np.sum(sv > 1e-12 * np.maximum(sv[:, :1], 1e-300), axis=1)
    # keep only the components along the null space (rows of vt beyond the rank)
    mask = np.arange(4)[None, :] >= rank[:, None]
    coef = np.einsum("kij,kj->ki", vt, g) * mask
    u = np.einsum("ki,kij->kj", coef, vt)
    return u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)


def _boundary_inequalities(surface: CSurface, boundaries: list[Boundary], rmse: dict[str, float],
                           eps_factor: float) -> list[tuple]:
    """The extra primitives of every boundary formation (those not on S), each once, in the
    order the boundaries name them: (contact, params, eps [m]), eps = eps_factor x the
    primitive's RMSE [m] (0.5 mm where none is known)."""
    own = {c.label for c in surface.contacts}
    extra, seen = [], set()
    for b in boundaries:
        for c, p in zip(b.surface.contacts, b.surface.params):
            if c.label not in own and c.label not in seen:
                seen.add(c.label)
                extra.append((c, p, eps_factor * rmse.get(c.label, 5e-4)))
    return extra


def _interior_chains(surface: CSurface, interior: list[np.ndarray], smoothed: bool) -> list[np.ndarray]:
    """Each visit's demonstrated points (n, 4) projected onto S (the tracker's noise smoothed
    out first unless ``smoothed``), keeping those the projection reaches; ValueError if none."""
    chains = []
    for pts in interior:
        x, ok = surface.project(pts if smoothed else smooth_track(pts))
        if ok.any():
            chains.append(x[ok])
    if not chains:
        raise ValueError("no interior points project onto the surface")
    return chains


def _bounded_region(task: TaskGeometry, surface: CSurface, extra: list, inner: np.ndarray,
                    touched: list[np.ndarray], keep_off: dict, extent_margin: float) -> Region:
    """The bounded region of S from its demonstrated points inner (n, 4): the sign patterns of
    the boundary inequalities they show; a band (the range of phi [m] they showed) for an
    inequality none of them clears by eps, which tells nothing about which side is free; and
    each contact's touched stretch [m] of its edge (inner and the touched boundary points
    ``touched``), widened by extent_margin [m]."""
    if surface.contacts:
        u = np.vstack([surface.along(t) for t in [inner] + touched])
        extent = np.column_stack([u.min(axis=0) - extent_margin, u.max(axis=0) + extent_margin])
    else:
        extent = None
    phi = _phis(task, extra, inner)
    pat = _signs(extra, phi)
    bands = {}
    for j in range(pat.shape[1]):
        if not np.any(pat[:, j] != 0):
            bands[j] = (float(phi[:, j].min()), float(phi[:, j].max()))
            pat[:, j] = 1
    patterns = {tuple(r) for r in pat if np.all(r != 0)} if pat.shape[1] else {()}
    return Region(task, surface, extra, patterns, bands, extent, keep_off)


def _likely_free(region: Region, boundaries: list[Boundary], cfg: RoadmapSettings,
                 rng: np.random.Generator) -> tuple[np.ndarray, list[float]]:
    """Likely-free points (F, 4) next to the clean boundary segments, and the md [m, C-space
    metric] of each segment that drew some: from a random point R of a segment, a point on S
    at a random distance in (0, md] along a random tangent direction, projected onto S and
    kept inside the region, the task's limits and the clearance [m] asked."""
    task, surface, w = region.task, region.surface, region.task.metric_weights
    hold_delta = not any(c.part == "head" for c in surface.contacts)
    drawn, mds = [], []
    for b in boundaries:
        for clean in b.clean:
            if len(clean) < 2:
                continue
            md = cfg.md_factor * max(task.path_length(clean), 1e-4)
            mds.append(md)
            k = max(1, cfg.samples // max(1, len(b.clean)))
            r = clean[rng.integers(0, len(clean), k)]
            dst = rng.uniform(0, 1, k) * md
            dst = np.where(dst <= 0, md, dst)
            dirs = _tangent_directions(surface.jacobian(r), w, rng, hold_delta=hold_delta)
            drawn.append(r + (dst[:, None] * dirs) / w)
    if not drawn:
        return np.zeros((0, 4)), mds
    # every segment's draws projected and tested at once (each point's projection and tests
    # are its own, so the same points as segment by segment)
    q, ok = surface.project(np.vstack(drawn))
    inside, phi = region.inside(q)
    keep = ok & inside & task.within_limits(q)
    return q[_clear_phi(region.clearance, phi, q, keep)], mds


def _join_distance(task: TaskGeometry, chains: list[np.ndarray], mcd_d: float | None) -> float:
    """mcd_d [m, C-space metric]: the setting if given, else the paper's rule (the largest step
    between successive interior points), but not beyond ten typical (median) steps: one tracker
    glitch must not join every chain to every other; 0 if no chain has two points."""
    if mcd_d is not None:
        return mcd_d
    steps = [task.distance(c[1:], c[:-1]) for c in chains if len(c) > 1]
    if not steps:
        return 0.0
    return min(max(float(s.max()) for s in steps), 10 * float(np.median(np.concatenate(steps))))


def _chain_edges(chains: list[np.ndarray]) -> np.ndarray:
    """(E, 2) node index pairs of successive points of each chain, the chains numbered in turn."""
    starts = np.cumsum([0] + [len(c) for c in chains[:-1]])
    return np.vstack([np.column_stack([i, i + 1]) for i in
                      (np.arange(off, off + len(c) - 1) for off, c in zip(starts, chains))])


def _join_edges(task: TaskGeometry, chains: list[np.ndarray], mcd_d: float) -> np.ndarray:
    """(J, 2) node index pairs of interior points within mcd_d [m] of each other on different
    chains, or on one chain where it comes back (more than RETURN_FACTOR x mcd_d along it
    between them: its next few points are not a return)."""
    if mcd_d <= 0:
        return np.zeros((0, 2), dtype=int)
    w = task.metric_weights
    owner = np.concatenate([np.full(len(c), j) for j, c in enumerate(chains)])
    pairs = cKDTree(np.vstack(chains) * w).query_pairs(mcd_d, output_type="ndarray")
    if len(pairs):
        arc = np.concatenate([np.r_[0.0, np.cumsum(task.distance(c[1:], c[:-1]))] for c in chains])
        back = np.abs(arc[pairs[:, 0]] - arc[pairs[:, 1]]) > RETURN_FACTOR * mcd_d
        pairs = pairs[(owner[pairs[:, 0]] != owner[pairs[:, 1]]) | back]
    return pairs


def _link_edges(region: Region, nodes: np.ndarray, n_in: int, mcd_l: float, cfg: RoadmapSettings) -> np.ndarray:
    """(L, 2) node index pairs within mcd_l [m] of each other, at least one of them likely-free
    (index n_in or beyond), whose straight line stays in the region: each node to at most
    ``neighbours`` nearest, so that construction stays N log N however densely the likely-free
    points are drawn."""
    w = region.task.metric_weights
    k = min(cfg.neighbours + 1, len(nodes))
    dd, ii = cKDTree(nodes * w).query(nodes * w, k=k, distance_upper_bound=mcd_l)
    src = np.repeat(np.arange(len(nodes)), k - 1)
    dst = ii[:, 1:].ravel()
    keep = np.isfinite(dd[:, 1:].ravel()) & (dst < len(nodes))
    pairs = np.unique(np.sort(np.column_stack([src[keep], dst[keep]]), axis=1), axis=0)
    pairs = pairs[(pairs[:, 0] >= n_in) | (pairs[:, 1] >= n_in)]  # L and K links
    return pairs[_lines_valid(region, nodes[pairs[:, 0]], nodes[pairs[:, 1]], cfg.line_checks)]


def _edge_graph(task: TaskGeometry, nodes: np.ndarray, pairs: np.ndarray) -> coo_matrix:
    """The symmetric sparse (N, N) matrix of the edges' lengths [m, C-space metric, at least
    1e-12 so that none is lost as a zero] for node index pairs (E, 2)."""
    r, c = pairs[:, 0], pairs[:, 1]
    d = np.maximum(task.distance(nodes[r], nodes[c]), 1e-12)
    return coo_matrix((np.r_[d, d], (np.r_[r, c], np.r_[c, r])), shape=(len(nodes), len(nodes)))


def build_roadmap(task: TaskGeometry, surface: CSurface, interior: list[np.ndarray], boundaries: list[Boundary],
                  rmse: dict[str, float], settings: RoadmapSettings | None = None,
                  rng: np.random.Generator | None = None, smoothed: bool = False,
                  clearance: dict[str, Callable[[np.ndarray], np.ndarray]] | None = None) -> Roadmap:
    """Build the roadmap of one C-surface from its interior chains and boundary segments.

    interior: the demonstrated points (n, 4) of each visit of the formation (measured, or with
    the tracker noise already taken out if ``smoothed``); rmse: the RMSE [m] of each primitive
    surface (label -> m), for eps; clearance: per boundary primitive (label), the distance [m]
    likely-free points and links must keep from it at configurations q (N, 4) (where its
    position is not known well enough; none given: eps alone).
    """
    cfg = settings or RoadmapSettings()
    rng = rng or np.random.default_rng(0)
    extra = _boundary_inequalities(surface, boundaries, rmse, cfg.eps_factor)
    keep_off = {j: (clearance or {})[c.label] for j, (c, _, _) in enumerate(extra) if c.label in (clearance or {})}
    chains = _interior_chains(surface, interior, smoothed)
    inner = np.vstack(chains)
    region = _bounded_region(task, surface, extra, inner, [c for b in boundaries for c in b.clean], keep_off,
                             cfg.extent_margin)
    free, mds = _likely_free(region, boundaries, cfg, rng)
    md_mean = float(np.mean(mds)) if mds else 0.0
    mcd_l = cfg.mcd_l_factor * md_mean
    mcd_d = _join_distance(task, chains, cfg.mcd_d)
    nodes = np.vstack([inner, free])
    kind = np.r_[np.zeros(len(inner), dtype=int), np.ones(len(free), dtype=int)]
    # edges: D (chains and joins), L (free-free) and K (interior-free) links
    joins = _join_edges(task, chains, mcd_d)
    links = _link_edges(region, nodes, len(inner), mcd_l, cfg) if mcd_l > 0 and len(free) else np.zeros((0, 2), int)
    pairs = np.vstack([_chain_edges(chains), joins, links])
    info = {"n_interior": len(inner), "n_free": len(free), "n_chains": len(chains), "mcd_l": mcd_l, "mcd_d": mcd_d,
            "md_mean": md_mean, "banded": [extra[j][0].label for j in region.bands],
            "kept_clear": [extra[j][0].label for j in keep_off], "n_joins": int(len(joins)), "n_edges": int(len(pairs))}
    return Roadmap(task, surface, nodes, kind, _edge_graph(task, nodes, pairs), extra, region.patterns, mcd_l, info,
                   region.extent, region.bands, keep_off, cfg)
