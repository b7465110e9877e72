"""The C-space model file, ``pbd-model/1`` (../shared/spec/formats.md): writer and reader.

The writer is atomic (pbd.io.atomic); the reader checks every field later stages use (types,
finite numbers, unit normals, labels the task knows) and raises ModelFormatError naming the
file and the field, never a shortened model.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pbd.errors import ConfigError, FileFormatError, InputError
from pbd.io.atomic import write_text
from pbd.io.demo import truth_geometry
from pbd.io.jsonio import read_json
from pbd.learn.drift import DriftSettings
from pbd.task.contacts import FREE, parse_formation
from pbd.task.geometry import TaskGeometry

if TYPE_CHECKING:  # the reader (pbd denoise) need not load the fitting stack
    from pbd.learn.pipeline import LearnResult

FORMAT = "pbd-model/1"


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def model_dict(res: LearnResult) -> dict:
    """The model as JSON-ready data: surfaces with ids c1.., states with their primitive sets."""
    ids = {label: f"c{i + 1}" for i, label in enumerate(res.fits)}
    surfaces = []
    for label, f in res.fits.items():
        c = f.contact
        ind = res.independent[label]
        surfaces.append({
            "id": ids[label], "contact": label, "type": c.type, "part": c.part, "support": c.support,
            "params": f.params, "rmse": _num(f.rmse), "n_points": f.n_points, "n_outliers": f.n_outliers,
            "states": f.states, "demos": f.demos,
            "identified": bool(f.identified), "reason": f.reason, "method": f.method,
            "se": {"c": _num(f.se[0]), "d": _num(f.se[1]), "normal_rad": _num(f.se[2]), "b": _num(f.se[3])},
            "position_se": _num(f.position_se), "condition": _num(f.condition),
            **({"cov": np.asarray(f.extra["cov"]).tolist()} if "cov" in f.extra else {}),
            "independent": {"params": ind.params, "identified": bool(ind.identified), "rmse": _num(ind.rmse)},
        })
    states = []
    for label, (pts, visits, demos) in sorted(res.datasets.formations.items()):
        prims = [] if label == FREE else sorted(p.label for p in parse_formation(label, res.task))
        states.append({"label": label, "primitive_set": [ids[p] for p in prims if p in ids], "visits": visits,
                       "demos": demos, "n_points": int(len(pts))})
    out = {"format": FORMAT, "task": res.task.name, "segmentation": res.segmentation, "fit": res.method,
           "surfaces": surfaces, "states": states}
    if res.holder is not None:
        out["holder"] = holder_dict(res)
    if res.drift is not None:  # later stages take the same drift out of the recordings
        out["drift"] = {"settings": asdict(res.drift),
                        "largest_mm": {k: float(1e3 * np.abs(o).max(initial=0.0)) for k, o in res.offsets.items()}}
    if res.evaluation:
        out["evaluation"] = json.loads(json.dumps(res.evaluation, default=float))
    return out


def holder_dict(res: LearnResult) -> dict:
    """The holder fit: its placement against the CAD (about ``about``) with one-sigma
    uncertainties, the residual scale, and the fitted polygons (``geometry``)."""
    fit = res.holder
    g, sd = fit.placement, fit.placement_sd
    return {"placement": {"y": float(g[0]), "z": float(g[1]), "angle_rad": float(g[2])},
            "placement_sd": {"y": float(sd[0]), "z": float(sd[1]), "angle_rad": float(sd[2])},
            "about": fit.model.c0.tolist(), "sigma": float(fit.sigma),
            "samples": int(len(fit.inliers)), "outliers": int(np.count_nonzero(~fit.inliers)),
            "geometry": truth_geometry(fit.geometry()), "tracker_drift": _drift_dict(fit.drift)}


def _drift_dict(drift) -> dict | None:
    """The tracker drift fitted with the holder (pbd.learn.tracker_drift): its walk [m /
    sqrt(s)], knot spacing [s], rms and largest offset [m] over the contacts, and per
    demonstration its knots (t [s since its recording began], y, z [m]). None without."""
    if drift is None:
        return None
    return {"walk": drift.prior.walk, "knot_spacing": drift.prior.knot_spacing, "rms": drift.rms,
            "largest": drift.largest,
            "demos": {name: {"t": t.tolist(), "y": o[:, 0].tolist(), "z": o[:, 1].tolist()}
                      for name, (t, o) in drift.knots.items()}}


def write_model(res: LearnResult, path: str | Path) -> Path:
    """Write the model atomically (pbd.io.atomic: a failed write leaves the previous file)."""
    return write_text(path, json.dumps(model_dict(res), indent=1, allow_nan=False) + "\n")


@dataclass
class ModelSurface:
    """A surface as read back: label, type, part, params (b, c, d, e, f), identified.

    position_se [m]: largest standard error of the surface's position where it was touched;
    cov: covariance of its parameters (c [m], d [m], normal angle alpha [rad], b [m]), (4, 4),
    where the model gives it (None: only position_se is known)."""

    id: str
    contact: str
    type: str
    part: str
    params: dict[str, float]
    identified: bool
    rmse: float | None
    states: list[str] = field(default_factory=list)
    n_points: int = 0
    position_se: float | None = None
    cov: np.ndarray | None = None
    _jacobian: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def x(self) -> np.ndarray:
        """The parameters as (c, d, alpha, b) [m, m, rad, m]."""
        p = self.params
        return np.array([p["c"], p["d"], math.atan2(p["f"], p["e"]), p["b"]])

    def position_sd(self, q: np.ndarray, task: TaskGeometry) -> np.ndarray:
        """Standard deviation [m] of the surface's position (its phi) at configurations q (N, 4):
        how far the true surface may be from the fitted one there, one sigma. From the
        parameter covariance where there is one (it grows away from where the surface was
        touched), else position_se everywhere (inf where unknown)."""
        from pbd.learn.regression import SurfaceModel

        q = np.atleast_2d(np.asarray(q, dtype=float))
        if self.cov is None:
            se = self.position_se if self.position_se is not None else math.inf
            return np.full(len(q), float(se))
        if self._jacobian is None or self._jacobian[0] is not task:
            self._jacobian = (task, SurfaceModel(self.type, self.part, task), self.x)
        _, sm, x = self._jacobian
        jac = sm.jacobian(x, q)
        return np.sqrt(np.clip(np.einsum("ni,ij,nj->n", jac, self.cov, jac), 0.0, None))


@dataclass
class CSpaceModel:
    task: str
    surfaces: dict[str, ModelSurface]
    states: list[dict]
    segmentation: str = "refined"
    drift: DriftSettings | None = None  # the drift estimation learning used (None: none)
    holder: dict | None = None  # the holder fit (placement, its SD, fitted polygons), as written

    def surface(self, contact: str) -> ModelSurface:
        return self.surfaces[contact]

    def geometry(self, task: TaskGeometry) -> TaskGeometry | None:
        """The task with the holder fit's polygons (supports, body, head) in place of the CAD's:
        where the model says the parts are. None for a model without a holder fit."""
        if self.holder is None:
            return None
        from pbd.learn.evaluation import with_polygons

        return with_polygons(task, self.holder["geometry"])


class ModelFormatError(FileFormatError):
    """A C-space model file (pbd-model/1) is malformed."""


def _surface(s, where: str, path: Path, task: TaskGeometry | None) -> ModelSurface:
    def bad(reason: str) -> ModelFormatError:
        return ModelFormatError(path, f"{where}: {reason}")

    if not isinstance(s, dict):
        raise bad(f"must be an object, got {type(s).__name__}")
    params = s.get("params")
    if not isinstance(params, dict) or not all(_is_number(params.get(k)) for k in "bcdef"):
        raise bad(f"params must hold the numbers b, c, d, e, f, got {params!r}")
    params = {k: float(params[k]) for k in "bcdef"}
    if abs(math.hypot(params["e"], params["f"]) - 1) > 1e-6:
        raise bad("normal (e, f) is not a unit vector")
    fields = {k: s.get(k) for k in ("id", "contact", "type", "part")}
    missing = [k for k, v in fields.items() if not isinstance(v, str)]
    if missing:
        raise bad(f"{', '.join(missing)} must be strings")
    states, n_points = s.get("states", []), s.get("n_points", 0)
    if not (isinstance(states, list) and all(isinstance(x, str) for x in states)):
        raise bad("states must be a list of formation labels")
    if not (isinstance(n_points, int) and not isinstance(n_points, bool) and n_points >= 0):
        raise bad(f"n_points must be a non-negative integer, got {n_points!r}")
    for key in ("rmse", "position_se"):
        if s.get(key) is not None and not _is_number(s[key]):
            raise bad(f"{key} must be a number or null, got {s[key]!r}")
    if not isinstance(s.get("identified", True), bool):
        raise bad(f"identified must be true or false, got {s['identified']!r}")
    if task is not None:
        try:
            (c,) = parse_formation(fields["contact"], task)
        except InputError as exc:
            raise bad(str(exc)) from None
        except ValueError:
            raise bad(f"contact {fields['contact']!r} must be one primitive contact") from None
        wrong = [f"{k} {fields[k]!r} (the contact's is {v!r})" for k, v in (("type", c.type), ("part", c.part))
                 if fields[k] != v]
        if wrong:
            raise bad(f"{' and '.join(wrong)} does not agree with contact {fields['contact']!r}")
    return ModelSurface(fields["id"], fields["contact"], fields["type"], fields["part"], params,
                        s.get("identified", True), s.get("rmse"), states, n_points, s.get("position_se"),
                        _cov(s.get("cov"), bad))


def _state(st: dict, where: str, path: Path, task: TaskGeometry | None, ids: dict[str, str]) -> None:
    """A states entry checked against the surfaces (``ids``: surface id -> contact label): a
    formation label, and a primitive set of surface ids, each a contact of that formation."""
    label, prims = st.get("label"), st.get("primitive_set", [])
    if not isinstance(label, str):
        raise ModelFormatError(path, f"{where}: label must be a formation label, got {label!r}")
    if not (isinstance(prims, list) and all(isinstance(x, str) for x in prims)):
        raise ModelFormatError(path, f"{where}: primitive_set must be a list of surface ids")
    contacts = None
    if task is not None:
        try:
            contacts = set() if label == FREE else {c.label for c in parse_formation(label, task)}
        except InputError as exc:
            raise ModelFormatError(path, f"{where}: {exc}") from None
    for x in prims:
        if x not in ids:
            raise ModelFormatError(path, f"{where}: primitive_set names {x!r}, which is no surface's id")
        if contacts is not None and ids[x] not in contacts:
            raise ModelFormatError(path, f"{where}: primitive_set names {x!r} ({ids[x]}), which is not a "
                                         f"contact of {label!r}")


def _cov(value, bad) -> np.ndarray | None:
    """A surface's 4 x 4 parameter covariance: finite, symmetric, no negative variance."""
    if value is None:
        return None
    ok = isinstance(value, list) and len(value) == 4 and all(
        isinstance(row, list) and len(row) == 4 and all(_is_number(v) for v in row) for row in value)
    if not ok:
        raise bad("cov must be four rows of four numbers")
    cov = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0) or \
            np.max(np.abs(cov - cov.T)) > 1e-9 * max(float(np.max(np.abs(cov))), 1e-300):
        raise bad("cov must be a finite symmetric matrix with non-negative variances")
    return cov


def _holder(value, path: Path, task: TaskGeometry | None) -> dict | None:
    """The holder section: checked so that its polygons make a valid task (when the task is given)."""
    if value is None:
        return None
    if not isinstance(value, dict) or not isinstance(value.get("geometry"), dict):
        raise ModelFormatError(path, "holder must be an object with a 'geometry' object")
    if task is not None:
        from pbd.learn.evaluation import with_polygons

        try:
            with_polygons(task, value["geometry"])
        except (ConfigError, KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(path, f"holder.geometry: {exc}") from None
    return value


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def read_model(path: str | Path, task: TaskGeometry | None = None) -> CSpaceModel:
    """Read and check a pbd-model/1 file. Anything malformed raises ModelFormatError naming the
    file, the line (for text that is not JSON) and the field concerned (``surfaces[i]...``)."""
    path = Path(path)
    data = read_json(path, lambda reason, line=None: ModelFormatError(path, reason, line), "model file")
    return model_from_data(data, path, task)


def model_from_data(data, path: Path, task: TaskGeometry | None = None) -> CSpaceModel:
    """A CSpaceModel from a pbd-model/1 file's parsed JSON (:func:`model_dict`'s layout), checked
    as :func:`read_model` checks it; path names the source in a ModelFormatError."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        raise ModelFormatError(path, f"format is {found!r}, expected {FORMAT!r}")
    if not isinstance(data.get("surfaces", []), list) or not isinstance(data.get("states", []), list):
        raise ModelFormatError(path, "surfaces and states must be lists")
    if not all(isinstance(st, dict) for st in data.get("states", [])):
        raise ModelFormatError(path, "every entry of states must be an object")
    for key in ("task", "segmentation"):
        if not isinstance(data.get(key, ""), str):
            raise ModelFormatError(path, f"{key} must be a string, got {data[key]!r}")
    surfaces, ids = {}, {}
    for i, s in enumerate(data.get("surfaces", [])):
        ms = _surface(s, f"surfaces[{i}]", path, task)
        for seen, key, what in ((surfaces, ms.contact, "contact"), (ids, ms.id, "id")):
            if key in seen:
                raise ModelFormatError(path, f"surfaces[{i}]: {what} {key!r} is that of an earlier surface")
        surfaces[ms.contact], ids[ms.id] = ms, ms.contact
    for i, st in enumerate(data.get("states", [])):
        _state(st, f"states[{i}]", path, task, ids)
    drift = None
    if data.get("drift") is not None:
        from pbd.tomlconfig import typed_table

        if not isinstance(data["drift"], dict) or not isinstance(data["drift"].get("settings"), dict):
            raise ModelFormatError(path, "drift must be a table with a 'settings' table")
        try:
            drift = typed_table(DriftSettings, data["drift"]["settings"], "drift.settings")
        except ConfigError as exc:
            raise ModelFormatError(path, str(exc)) from None
        except ValueError as exc:
            raise ModelFormatError(path, f"drift.settings: {exc}") from None
    return CSpaceModel(str(data.get("task", "")), surfaces, list(data.get("states", [])),
                       str(data.get("segmentation", "refined")), drift, _holder(data.get("holder"), path, task))
