"""The C-space model file, ``pbd-model/1`` (../shared/spec/formats.md): writer and reader."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pbd.errors import InputError
from pbd.io.atomic import write_text
from pbd.learn.drift import DriftSettings
from pbd.learn.pipeline import LearnResult
from pbd.task.contacts import FREE, parse_formation
from pbd.task.geometry import TaskGeometry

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
            "independent": {"params": ind.params, "identified": bool(ind.identified), "rmse": _num(ind.rmse)},
        })
    states = []
    for label, (pts, visits, demos) in sorted(res.datasets.formations.items()):
        prims = [] if label == FREE else sorted(p.label for p in parse_formation(label, res.task))
        states.append({"label": label, "primitive_set": [ids[p] for p in prims if p in ids], "visits": visits,
                       "demos": demos, "n_points": int(len(pts))})
    out = {"format": FORMAT, "task": res.task.name, "segmentation": res.segmentation, "fit": res.method,
           "surfaces": surfaces, "states": states}
    if res.drift is not None:  # later stages take the same drift out of the recordings
        out["drift"] = {"settings": asdict(res.drift),
                        "largest_mm": {k: float(1e3 * np.abs(o).max(initial=0.0)) for k, o in res.offsets.items()}}
    if res.evaluation:
        out["evaluation"] = json.loads(json.dumps(res.evaluation, default=float))
    return out


def write_model(res: LearnResult, path: str | Path) -> Path:
    """Write the model atomically (pbd.io.atomic: a failed write leaves the previous file)."""
    return write_text(path, json.dumps(model_dict(res), indent=1, allow_nan=False) + "\n")


@dataclass
class ModelSurface:
    """A surface as read back: label, type, part, params (b, c, d, e, f), identified."""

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


@dataclass
class CSpaceModel:
    task: str
    surfaces: dict[str, ModelSurface]
    states: list[dict]
    segmentation: str = "refined"
    drift: DriftSettings | None = None  # the drift estimation learning used (None: none)

    def surface(self, contact: str) -> ModelSurface:
        return self.surfaces[contact]


def read_model(path: str | Path, task: TaskGeometry | None = None) -> CSpaceModel:
    """Read and check a pbd-model/1 file (one clear error naming the file and what is wrong)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: model file not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    if data.get("format") != FORMAT:
        raise InputError(f"{path}: format is {data.get('format')!r}, expected {FORMAT!r}")
    surfaces = {}
    for i, s in enumerate(data.get("surfaces", [])):
        where = f"{path}: surfaces[{i}]"
        try:
            params = {k: float(s["params"][k]) for k in "bcdef"}
            ms = ModelSurface(str(s["id"]), str(s["contact"]), str(s["type"]), str(s["part"]), params,
                              bool(s.get("identified", True)), s.get("rmse"), list(s.get("states", [])),
                              int(s.get("n_points", 0)), s.get("position_se"))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: missing or bad field ({exc})") from None
        if not all(np.isfinite(list(params.values()))):
            raise InputError(f"{where}: non-finite parameter")
        if abs(math.hypot(params["e"], params["f"]) - 1) > 1e-6:
            raise InputError(f"{where}: normal (e, f) is not a unit vector")
        if task is not None:
            try:
                parse_formation(ms.contact, task)
            except InputError as exc:
                raise InputError(f"{where}: {exc}") from None
        surfaces[ms.contact] = ms
    drift = None
    if data.get("drift") is not None:
        from pbd.errors import ConfigError
        from pbd.tomlconfig import typed_table

        if not isinstance(data["drift"], dict) or not isinstance(data["drift"].get("settings"), dict):
            raise InputError(f"{path}: drift must be a table with a 'settings' table")
        try:
            drift = typed_table(DriftSettings, data["drift"]["settings"], f"{path}: drift.settings")
        except ConfigError as exc:
            raise InputError(str(exc)) from None
        except ValueError as exc:
            raise InputError(f"{path}: drift.settings: {exc}") from None
    return CSpaceModel(str(data.get("task", "")), surfaces, list(data.get("states", [])),
                       str(data.get("segmentation", "refined")), drift)
