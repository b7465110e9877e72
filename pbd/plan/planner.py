"""Denoising the demonstrations into one robot command (``pbd denoise``).

Every demonstrated segment is denoised on its C-surface (:mod:`pbd.plan.roadmap`), falling
back to the demonstrated path projected onto the surface where the surface is not usable or
the roadmap cannot connect its ends (``method`` says which). At the task level the best
sequence of states is chosen (:mod:`pbd.plan.taskgraph`), and the command chains one path per
state of it, planned on each state's roadmap from the arrival point to the departure point,
even where consecutive states were demonstrated in different demonstrations.
"""

from __future__ import annotations

import json
import logging
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from pbd.io.demo import Demonstration
from pbd.learn.datasets import Segment, segments_of
from pbd.learn.model import CSpaceModel
from pbd.plan.csurface import CSurface
from pbd.plan.roadmap import Boundary, Roadmap, RoadmapSettings, build_roadmap
from pbd.plan.taskgraph import best_sequence, transition_graph
from pbd.task.contacts import FREE, assembled_formation, formation_label, parse_formation
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)

FORMAT = "pbd-plan/1"


@dataclass(frozen=True)
class PlannerSettings:
    """usable_position [m]: a surface serves planning when three standard errors of its
    position where it was touched stay within this; min_points: and it has this many points;
    smoothing: window [samples, odd] of the local fit that takes the tracker noise out of a
    demonstrated path before it is used as it is."""

    usable_position: float = 1e-3
    min_points: int = 20
    smoothing: int = 9
    roadmap: RoadmapSettings = RoadmapSettings()
    seed: int = 0


@dataclass
class PlanSegment:
    state: str
    demo: str
    index: int
    demonstrated: np.ndarray
    derived: np.ndarray
    method: str
    reason: str = ""
    start: int = 0  # samples [start, stop) of the demonstration
    stop: int = 0


@dataclass
class Plan:
    sequence: list[str]
    segments: list[PlanSegment]
    command: np.ndarray
    command_methods: list[str]
    info: dict = field(default_factory=dict)


def _usable(model: CSpaceModel, label: str, cfg: PlannerSettings) -> bool:
    s = model.surfaces.get(label)
    if s is None or s.n_points < cfg.min_points or s.position_se is None:
        return False
    return 3 * float(s.position_se) <= cfg.usable_position


def _surface(task: TaskGeometry, model: CSpaceModel, state: str) -> CSurface:
    contacts = tuple(sorted(parse_formation(state, task)))
    return CSurface(task, contacts, tuple(model.surfaces[c.label].params for c in contacts))


class Planner:
    """Roadmaps of every visited state, built once, and planning on them."""

    def __init__(self, task: TaskGeometry, model: CSpaceModel, demos: list[Demonstration],
                 labels: dict[str, list[str]], settings: PlannerSettings | None = None):
        self.task, self.model = task, model
        self.cfg = settings or PlannerSettings()
        self.demos = {d.name: d for d in demos}
        self.segments: list[Segment] = [s for d in demos for s in segments_of(d.name, labels[d.name])]
        self.graph = transition_graph(self.segments)
        self.rmse = {k: float(s.rmse) for k, s in model.surfaces.items() if s.rmse is not None}
        self.roadmaps: dict[str, Roadmap | None] = {}
        self.reasons: dict[str, str] = {}


    def points(self, seg: Segment) -> np.ndarray:
        return self.demos[seg.demo].q[seg.start:seg.stop]

    def usable_state(self, state: str) -> tuple[bool, str]:
        bad = [c.label for c in parse_formation(state, self.task) if not _usable(self.model, c.label, self.cfg)]
        if bad:
            return False, f"surface not usable for planning: {', '.join(bad)}"
        return True, ""

    def roadmap(self, state: str) -> Roadmap | None:
        if state in self.roadmaps:
            return self.roadmaps[state]
        rm = None
        ok, why = self.usable_state(state)
        if ok:
            prims = parse_formation(state, self.task)
            boundaries = []
            for other in self.graph.nodes:
                if other == state:
                    continue
                oprims = parse_formation(other, self.task)
                if prims < oprims and self.usable_state(other)[0]:
                    surf = _surface(self.task, self.model, other)
                    clean = []
                    for seg in self.graph.nodes[other]["segments"]:
                        x, conv = surf.project(self.points(seg))
                        if conv.sum() >= 2:
                            clean.append(x[conv])
                    if clean:
                        boundaries.append(Boundary(other, surf, clean))
            interior = [self.points(s) for s in self.graph.nodes[state]["segments"]]
            try:
                # one random stream per state: the same plan whatever order states are visited in
                rng = np.random.default_rng([self.cfg.seed, zlib.crc32(state.encode())])
                rm = build_roadmap(self.task, _surface(self.task, self.model, state), interior, boundaries,
                                   self.rmse, self.cfg.roadmap, rng)
                if not boundaries:
                    why = "no boundary C-surface demonstrated: no likely-free region"
                elif rm.info["n_free"] == 0:
                    why = "no likely-free point inside the bounded region"
            except ValueError as exc:
                rm, why = None, str(exc)
        self.roadmaps[state] = rm
        self.reasons[state] = why
        return rm

    def fallback(self, state: str, pts: np.ndarray) -> np.ndarray:
        """The demonstrated path projected onto its C-surface (as it is where unusable), and
        pushed back onto any demonstrated boundary it crosses: the teacher's noise must not
        take the robot through a surface the teacher showed."""
        # the tracker's noise along the surface is not removed by projecting onto it, and can
        # reach into a support the demonstration never touched: smooth it first (local
        # quadratic fit over about 70 ms, Savitzky-Golay), keeping the ends
        smooth = pts.copy()
        win = min(self.cfg.smoothing, len(pts) - (1 - len(pts) % 2))
        if win >= 5:
            smooth = savgol_filter(pts, win, 2, axis=0)
            smooth[0], smooth[-1] = pts[0], pts[-1]
        if not self.usable_state(state)[0]:
            return smooth
        surf = _surface(self.task, self.model, state)
        x, ok = surf.project(smooth)
        x = np.where(ok[:, None], x, smooth)
        rm = self.roadmap(state)
        for c, params, stretch in (rm.boundary_stretch if rm is not None else []):
            one = CSurface(self.task, (c,), (params,))
            u = one.along(x)[:, 0]
            inside = (one.phi(x)[:, 0] < 0) & (u >= stretch[0]) & (u <= stretch[1])
            if inside.any():
                bound = CSurface(self.task, surf.contacts + (c,), surf.params + (params,))
                y, ok2 = bound.project(x[inside])
                x[np.flatnonzero(inside)[ok2]] = y[ok2]
        return x

    def plan_on(self, state: str, start: np.ndarray, goal: np.ndarray, demonstrated: np.ndarray) -> tuple[np.ndarray, str, str]:
        """Path on a state's C-surface from start to goal: (path, method, reason)."""
        rm = self.roadmap(state)
        if rm is not None and rm.info["n_free"] > 0:
            surf = rm.surface
            (s, g), ok = surf.project(np.vstack([start, goal]))
            path = rm.shortest(s, g) if ok.all() else None
            if path is not None:
                return path, "roadmap", ""
            reason = "the roadmap does not connect the arrival and departure points"
        else:
            reason = self.reasons.get(state, "")
        return self.fallback(state, demonstrated), "demonstrated", reason

    def via_point(self, p: np.ndarray, state: str, neighbour: str | None) -> np.ndarray:
        """A segment's end, projected onto its surface and, where the neighbouring state is
        one of its boundaries, onto that boundary as well (where the contact changes)."""
        target = state
        if neighbour is not None and parse_formation(state, self.task) < parse_formation(neighbour, self.task):
            target = neighbour
        if target == FREE or not self.usable_state(target)[0]:
            return p
        x, ok = _surface(self.task, self.model, target).project(p)
        return x[0] if ok[0] else p

    def denoise_all(self) -> list[PlanSegment]:
        out = []
        by_demo: dict[str, list[Segment]] = {}
        for seg in self.segments:
            by_demo.setdefault(seg.demo, []).append(seg)
        for demo, segs in by_demo.items():
            for i, seg in enumerate(segs):
                pts = self.points(seg)
                prev = segs[i - 1].state if i > 0 else None
                nxt = segs[i + 1].state if i + 1 < len(segs) else None
                start = self.via_point(pts[0], seg.state, prev)
                goal = self.via_point(pts[-1], seg.state, nxt)
                path, method, reason = self.plan_on(seg.state, start, goal, pts)
                if method != "roadmap":
                    path = np.vstack([start, path[1:-1], goal]) if len(path) > 2 else np.vstack([start, goal])
                out.append(PlanSegment(seg.state, demo, i, pts, path, method, reason, seg.start, seg.stop))
        return out


def denoise(task: TaskGeometry, model: CSpaceModel, demos: list[Demonstration], labels: dict[str, list[str]],
            settings: PlannerSettings | None = None) -> Plan:
    """Denoise every segment, choose the best state sequence and chain the robot command."""
    pl = Planner(task, model, demos, labels, settings)
    segs = pl.denoise_all()
    lengths: dict[str, list[float]] = {}
    for s in segs:
        lengths.setdefault(s.state, []).append(task.path_length(s.derived))
    goal = formation_label(assembled_formation(task))
    seq = best_sequence(pl.graph, goal, lambda st: min(lengths.get(st, [np.inf])))
    # which demonstrated segment of each state the command follows: the transitions are taken
    # from one demonstration for as long as it follows the sequence (so that a state the
    # roadmap cannot cross is crossed as that demonstration did), from another where not
    by_demo: dict[str, list[Segment]] = {}
    for sg in pl.segments:
        by_demo.setdefault(sg.demo, []).append(sg)
    chosen: list[tuple[str, int]] = []
    for a, b in zip(seq[:-1], seq[1:]):
        examples = pl.graph.edges[a, b]["examples"]
        pick = examples[0]
        if chosen:
            same = [e for e in examples if (e[0], e[1]) == chosen[-1]]
            pick = same[0] if same else pick
        if not chosen:
            chosen.append((pick[0], pick[1]))
        elif (pick[0], pick[1]) != chosen[-1]:
            log.info("command: %s is reached from a different demonstration (%s) than it was left", b, pick[0])
        chosen.append((pick[0], pick[2]))
    used = [by_demo[d][j] for d, j in chosen]
    ends = [pl.via_point(pl.points(used[0])[0], seq[0], None)]
    for k in range(len(seq) - 1):
        nxt = used[k + 1]
        ends.append(pl.via_point(pl.points(nxt)[0], seq[k + 1], seq[k]))
    ends.append(pl.via_point(pl.points(used[-1])[-1], seq[-1], None))
    parts, methods = [], []
    for k, state in enumerate(seq):
        pts = pl.points(used[k])
        path, method, reason = pl.plan_on(state, ends[k], ends[k + 1], pts)
        if method != "roadmap":
            log.info("state %s: command follows %s's demonstrated path (%s)", state, used[k].demo, reason)
            path = np.vstack([ends[k], path[1:-1], ends[k + 1]])
        parts.append(path)
        methods.append(method)
    command = np.vstack(parts)
    info = {"roadmaps": {st: (rm.info if rm is not None else None) for st, rm in pl.roadmaps.items()},
            "reasons": pl.reasons, "parts": parts}
    return Plan(seq, segs, command, methods, info)


def plan_dict(plan: Plan) -> dict:
    return {
        "format": FORMAT,
        "sequence": plan.sequence,
        "segments": [{"state": s.state, "demo": s.demo, "index": s.index, "demonstrated": s.demonstrated.tolist(),
                      "derived": s.derived.tolist(), "method": s.method, "reason": s.reason} for s in plan.segments],
        "command": plan.command.tolist(),
        "command_methods": plan.command_methods,
    }


def write_plan(plan: Plan, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plan_dict(plan), allow_nan=False))
    return path


def settings_from_toml(path: str | Path) -> PlannerSettings:
    """Planner settings from a TOML file's ``[denoise]`` table (the paper's rules by default).

    Keys: ``seed``, ``usable_position`` [m], ``min_points``, ``smoothing`` [samples] and, in
    ``[denoise.roadmap]``, every field of RoadmapSettings (``samples``, ``md_factor``,
    ``eps_factor``, ``mcd_l_factor``, ``mcd_d`` [m], ``extent_margin`` [m], ``line_checks``,
    ``neighbours``). An unknown key is an error, not ignored.
    """
    import tomllib
    from dataclasses import fields, replace

    from pbd.errors import ConfigError

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text()).get("denoise", {})
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    road = data.pop("roadmap", {})
    top = {f.name for f in fields(PlannerSettings)} - {"roadmap"}
    rfields = {f.name for f in fields(RoadmapSettings)}
    for table, allowed, where in ((data, top, "[denoise]"), (road, rfields, "[denoise.roadmap]")):
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise ConfigError(f"{path}: {where} has unknown key(s) {', '.join(unknown)} "
                              f"(known: {', '.join(sorted(allowed))})")
        for k, v in table.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ConfigError(f"{path}: {where} {k} must be a non-negative number, got {v!r}")
    try:
        return replace(PlannerSettings(), roadmap=replace(RoadmapSettings(), **road), **data)
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def read_plan(path: str | Path) -> dict:
    """Read a pbd-plan/1 file for the robot side: the sidecar fields as written, with
    ``command`` checked (a list of at least two finite [y, z, theta, delta]) and turned into an
    (n, 4) array. A bad file raises PlanFormatError naming the file and what is wrong."""
    from pbd.errors import PlanFormatError

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise PlanFormatError(path, "plan file not found (no such file)") from None
    except json.JSONDecodeError as exc:
        raise PlanFormatError(path, f"not valid JSON ({exc.msg})", exc.lineno) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        raise PlanFormatError(path, f"format is {found!r}, expected {FORMAT!r}")
    command = data.get("command")
    if not isinstance(command, list) or len(command) < 2:
        raise PlanFormatError(path, "'command' must list at least two C-space points")
    for i, p in enumerate(command):
        ok = isinstance(p, list) and len(p) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in p)
        if not ok:
            raise PlanFormatError(path, f"command[{i}] must be four finite numbers [y, z, theta, delta], got {p!r}")
    data["command"] = np.asarray(command, dtype=float)
    return data
