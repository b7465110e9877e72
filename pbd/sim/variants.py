"""Named, seeded variants of the demonstration simulator: recordings unlike our default set.

Customers' recordings will not look like our simulator's default: other rates and trackers,
force sensors with bias, friction, other teachers and holders, and a holder's CAD that is not
where the holder really is. Each variant here is a frozen :class:`Variant` in :data:`VARIANTS`
(name -> variant); :func:`variant_set` makes its set for a seed::

    from pbd.sim.variants import variant_set
    vs = variant_set("outside", seed=0)
    vs.demos   # pbd.io.demo.Demonstration, true_* columns and sidecar truth = the REAL holder
    vs.task    # the TaskGeometry as the user gives it (the CAD, misplaced where the variant says)
    vs.truth   # the real TaskGeometry the demonstrations were simulated on

``tools/make_variant.py NAME --seed S --out DIR`` writes a set with pbd's own writer and the
task as the user gives it (DIR/task.toml). Deterministic for (name, seed, n_demos): every
demonstration is :func:`pbd.sim.simulator.simulate_demo` of its index and the seed.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pbd.errors import ConfigError
from pbd.io.demo import Demonstration
from pbd.sim.sensors import SensorModel
from pbd.sim.simulator import SimulatorConfig
from pbd.task.geometry import TaskGeometry, default_task_path, geometry_from_dict, rotation

#: where the task files of the variants' holders are: copies of the repository's config/tasks/
#: shipped with the package, so that an installed pbd (not only a checkout) has them
TASK_DIR = Path(__file__).resolve().parent.parent / "data" / "tasks"


@dataclass(frozen=True)
class Placement:
    """How the holder's CAD as given differs from the holder as it really is: the CAD's supports
    (polygons and sensor origins) are the real ones turned by ``angle`` [rad, counter-clockwise]
    about a point and then moved by ``shift`` (y, z) [m]. The point is the centre of the body's
    seat rebate floor in the real holder (the middle of the bottom rebate's floor edge); the
    spindle (body and head) is as it really is."""

    shift: tuple[float, float] = (0.0, 0.0)
    angle: float = 0.0

    def pivot(self, truth_raw: dict) -> np.ndarray:
        """The point [m] the CAD is turned about: the centre of the real seat rebate's floor."""
        seat = truth_raw["body"].get("seat", truth_raw["supports"][0]["name"])
        sup = next(s for s in truth_raw["supports"] if s["name"] == seat)
        poly = np.asarray(sup["polygon"], dtype=float)
        k = int(sup["rebate_floor"])
        return 0.5 * (poly[k] + poly[(k + 1) % len(poly)])

    def apply(self, points: np.ndarray, pivot: np.ndarray) -> np.ndarray:
        """Real task-frame points (..., 2) [m] where the CAD puts them."""
        pts = np.asarray(points, dtype=float)
        return (pts - pivot) @ rotation(self.angle).T + pivot + np.asarray(self.shift, dtype=float)


@dataclass(frozen=True)
class Variant:
    """One named kind of recording.

    task_file: the real holder's task file in config/tasks/ (None: the embedded reference)
    config: the simulator's configuration (rate, sensors, friction, teachers)
    n_demos: demonstrations in a set unless variant_set is told otherwise
    cad: how the CAD as given is misplaced from the real holder (None: the CAD is the holder)
    """

    name: str
    description: str
    config: SimulatorConfig = field(default_factory=SimulatorConfig)
    task_file: str | None = None
    n_demos: int = 6
    cad: Placement | None = None


@dataclass
class VariantSet:
    """A variant's demonstrations for one seed; ``task`` is the holder as the user gives it (the
    CAD), ``truth`` the holder the demonstrations were made on (their sidecars' truth)."""

    name: str
    description: str
    demos: list[Demonstration]
    task: TaskGeometry
    truth: TaskGeometry
    task_toml: str
    seed: int
    variant: Variant
    traces: list = field(default_factory=list)  # pbd.sim.simulator.SimTrace of each demonstration


# --- the sensor models and teachers the variants use ---------------------------------------

#: the outside simulator's tracker: 100 Hz, 0.4 mm white noise, 0.75 mm rms slow drift, 0.2 % outliers
OUTSIDE_RATE_HZ = 100.0
OUTSIDE_TRACKER = dict(position_noise=0.0004, drift_rms=0.00075, outlier_rate=0.002)
#: force/torque sensor bias: offsets of 1-3 N and 0.1-0.3 N*m per channel, a slow 0.3 N / 0.03 N*m rms drift
BIAS = dict(force_bias=2.0, moment_bias=0.2, force_bias_drift=0.3, moment_bias_drift=0.03)
#: Coulomb friction coefficient of the supports, smoothed below 5 mm/s of slip
MU = 0.3
SLIP_SPEED = 0.005
#: the CAD as the user gives it: 2 mm right, 1.5 mm low and turned 0.8 degrees from the real holder
MISPLACED = Placement(shift=(0.002, -0.0015), angle=math.radians(0.8))

_DEFAULT = SimulatorConfig()


def _sensors(**changes) -> SensorModel:
    return replace(_DEFAULT.sensors, **changes)


def _config(**changes) -> SimulatorConfig:
    return replace(_DEFAULT, **changes)


_VARIANTS = (
    Variant("friction", f"reference holder with Coulomb friction (mu = {MU}, smoothed below {1000 * SLIP_SPEED:g} "
                        "mm/s of slip) in the support wrenches; the default six teachers",
            _config(friction=MU, slip_speed=SLIP_SPEED)),
    Variant("bias", "reference holder; force/torque sensors with a bias per channel per demonstration "
                    "(1-3 N, 0.1-0.3 N*m) and a slow bias drift (0.3 N, 0.03 N*m rms)",
            _config(sensors=_sensors(**BIAS))),
    Variant("rate100_drift", "reference holder recorded at 100 Hz: tracker noise 0.4 mm, slow drift 0.75 mm rms, "
                             "0.2 % gross outliers",
            _config(rate_hz=OUTSIDE_RATE_HZ, sensors=_sensors(**OUTSIDE_TRACKER))),
    Variant("pivot", "reference holder; a teacher who puts the base corner on the seat floor and pivots the "
                     "spindle up about it without sliding (from the left and from the right)",
            _config(strategies=("pivot", "pivot-right")), n_demos=4),
    Variant("tipped", "reference holder; a teacher who carries the spindle in past horizontal (theta starting at "
                      "1.74-1.77 rad, towards the side they come from), tips it up, then base first",
            _config(strategies=("tipped", "tipped-right")), n_demos=4),
    Variant("offset_narrow", "holder with the top rebate 10 mm left of the bottom one and a spindle narrower than its "
                             "rebates (config/tasks/spindle_offset_narrow.toml): every demonstration ends seated "
                             "tilted on three contacts, body.v0/bottom.e4+head.v2/top.e2+top.v4/head.e1; the default "
                             "six teachers", _config(), task_file="spindle_offset_narrow.toml"),
    Variant("cad_misplaced", "reference holder; the CAD as given is the real holder moved 2 mm right (+y), 1.5 mm "
                             "down and turned 0.8 degrees counter-clockwise about the centre of the seat rebate floor",
            _config(), cad=MISPLACED),
)

_OUTSIDE = _config(rate_hz=OUTSIDE_RATE_HZ, sensors=_sensors(**OUTSIDE_TRACKER, **BIAS), friction=MU,
                   slip_speed=SLIP_SPEED, strategies=("tipped-pivot", "base-first", "tipped-pivot", "base-first-detour"))
_OUTSIDE_TEXT = ("100 Hz, tracker noise 0.4 mm, drift 0.75 mm rms, 0.2 % outliers; friction (mu 0.3), impact spikes "
                 "and sensor bias in the wrenches; four demonstrations by two teachers, one tipping the spindle in "
                 "from past horizontal (1.74-1.77 rad) and pivoting the base on its corner without sliding, one "
                 "base first (from the left, then from the right with a detour); the CAD misplaced as in "
                 "cad_misplaced")
_VARIANTS += (
    Variant("outside", "reference holder, as close to the outside simulator as we can: " + _OUTSIDE_TEXT,
            _OUTSIDE, n_demos=4, cad=MISPLACED),
    Variant("outside_offset", "offset-narrow holder (as offset_narrow), as close to the outside simulator as we can: "
            + _OUTSIDE_TEXT, _OUTSIDE, task_file="spindle_offset_narrow.toml", n_demos=4, cad=MISPLACED),
)

#: every variant by name
VARIANTS: dict[str, Variant] = {v.name: v for v in _VARIANTS}


# --- task files ----------------------------------------------------------------------------


def task_path(variant: Variant) -> Path:
    """The real holder's task file of a variant."""
    if variant.task_file is None:
        return default_task_path()
    path = TASK_DIR / variant.task_file
    if not path.is_file():
        raise ConfigError(f"variant '{variant.name}': task file {path} not found (pbd/data/tasks/ of the package)")
    return path


def _raw(path: Path) -> dict:
    with path.open("rb") as fh:
        return tomllib.load(fh)


def misplaced_raw(raw: dict, placement: Placement) -> dict:
    """The task data (as read from TOML) with its supports where the CAD puts them."""
    pivot = placement.pivot(raw)
    out = {k: v for k, v in raw.items()}
    supports = []
    for s in raw["supports"]:
        s = dict(s)
        s["polygon"] = placement.apply(np.asarray(s["polygon"], dtype=float), pivot).tolist()
        if "sensor_origin" in s:
            s["sensor_origin"] = placement.apply(np.asarray(s["sensor_origin"], dtype=float), pivot).tolist()
        supports.append(s)
    out["supports"] = supports
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{v!r} cannot be written to a task file")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"{type(v).__name__} in a task file")


def to_toml(data: dict, header: str = "") -> str:
    """TOML text of task data (tables of scalars and arrays, arrays of tables), read back equal
    by tomllib (floats written with repr, the shortest exact form)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    plain = {k: v for k, v in data.items() if not isinstance(v, (dict, list)) or
             (isinstance(v, list) and not (v and isinstance(v[0], dict)))}
    for k, v in plain.items():
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in data.items():
        if k in plain:
            continue
        tables = v if isinstance(v, list) else [v]
        for t in tables:
            lines += ["", f"[[{k}]]" if isinstance(v, list) else f"[{k}]"]
            for kk, vv in t.items():
                if isinstance(vv, dict):
                    raise TypeError(f"nested table {k}.{kk} in a task file")
                lines.append(f"{kk} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"


def cad_as_given(variant: Variant) -> tuple[TaskGeometry, TaskGeometry, str]:
    """(task as the user gives it, real task, the given task's TOML text) of a variant."""
    path = task_path(variant)
    raw = _raw(path)
    truth = geometry_from_dict(raw, str(path))
    given = misplaced_raw(raw, variant.cad) if variant.cad is not None else raw
    header = f"Task as the user gives it for variant '{variant.name}' (pbd.sim.variants), from {path.name}."
    if variant.cad is not None:
        c = variant.cad
        header += (f"\nThe supports are the real holder's turned {math.degrees(c.angle):g} degrees about the centre of "
                   f"the seat rebate floor\nand moved ({1000 * c.shift[0]:g}, {1000 * c.shift[1]:g}) mm: "
                   "a misplaced CAD. The demonstrations' sidecars hold the real holder.")
    text = to_toml(given, header)
    task = geometry_from_dict(tomllib.loads(text), f"<variant {variant.name}: task as given>")
    return task, truth, text


# --- sets ----------------------------------------------------------------------------------


def variant_demo(name: str, seed: int, index: int):
    """Demonstration number ``index`` of variant ``name``'s set for ``seed``, and its
    :class:`pbd.sim.simulator.SimTrace`: what variant_set gives, one at a time."""
    from pbd.sim.simulator import simulate_trace
    from pbd.task.geometry import load_task

    v = VARIANTS[name]
    demo, trace = simulate_trace(load_task(task_path(v)), index, seed, v.config)
    demo.meta["variant"] = v.name
    return demo, trace


def _simulate_one(args):
    return variant_demo(*args)


def _ignore_interrupts() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent reports Ctrl-C and ends the pool


def assemble(name: str, seed: int, made: list) -> VariantSet:
    """The VariantSet of variant ``name`` from its demonstrations 0, 1, ... (variant_demo's)."""
    v = VARIANTS[name]
    task, truth, text = cad_as_given(v)
    return VariantSet(v.name, v.description, [d for d, _ in made], task, truth, text, seed, v, [t for _, t in made])


def variant_set(name: str, seed: int, n_demos: int | None = None, jobs: int = 1) -> VariantSet:
    """The demonstrations of variant ``name`` for ``seed`` (``n_demos`` of them, the variant's
    own number by default), simulated on the real holder, in ``jobs`` processes."""
    if name not in VARIANTS:
        raise KeyError(f"no simulator variant {name!r} (known: {', '.join(VARIANTS)})")
    v = VARIANTS[name]
    n = v.n_demos if n_demos is None else int(n_demos)
    if n < 1:
        raise ValueError(f"n_demos must be at least 1, got {n}")
    work = [(name, seed, i) for i in range(n)]
    if jobs <= 1 or n == 1:
        done = [_simulate_one(w) for w in work]
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(jobs, n), initializer=_ignore_interrupts) as pool:
            done = list(pool.map(_simulate_one, work))
    return assemble(name, seed, done)
