"""Rules of the drivers' code: errors caught by name, and the stop carried into summary.json as
its StopReason's value as well as in words."""

from __future__ import annotations

import ast
import json
import signal
from pathlib import Path

import numpy as np

from drivers.streaming import COMPLETED, Stop, StopReason, StreamResult

DRIVERS = Path(__file__).resolve().parent.parent / "drivers"
BROAD = {"Exception", "BaseException"}


def _broad_handlers(path: Path) -> list[int]:
    """Lines of `except:`, `except Exception` and `except BaseException` (alone or in a tuple)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.ExceptHandler):
            continue
        names = node.type.elts if isinstance(node.type, ast.Tuple) else [node.type]
        if node.type is None or any(isinstance(n, ast.Name) and n.id in BROAD for n in names):
            out.append(node.lineno)
    return out


def test_the_drivers_catch_errors_by_name():
    found = {str(p.relative_to(DRIVERS)): lines for p in sorted(DRIVERS.rglob("*.py"))
             if (lines := _broad_handlers(p))}
    assert found == {}


def test_the_broad_handler_check_sees_each_form(tmp_path):
    src = tmp_path / "x.py"
    src.write_text("try:\n    pass\nexcept:\n    pass\ntry:\n    pass\nexcept (KeyError, Exception):\n    pass\n"
                   "try:\n    pass\nexcept BaseException:\n    pass\ntry:\n    pass\nexcept KeyError:\n    pass\n")
    assert _broad_handlers(src) == [3, 7, 11]


def _result(stop: Stop) -> StreamResult:
    n = 5
    return StreamResult(stop, None if stop is COMPLETED else 3, np.arange(n) * 0.004, np.zeros((n, 2)),
                        np.zeros((n, 2)), np.zeros(n), 0, np.full(n, np.nan), True, lag=1)


def test_summary_json_gives_the_stop_in_words_and_as_its_stop_reason():
    stop = Stop(StopReason.DRIVE_FAULT, "panda_joint5 0x5000 device hardware", "panda_joint5")
    summary = json.loads(json.dumps(_result(stop).summary(), default=float))
    assert summary["stop_reason"] == "drive fault: panda_joint5 0x5000 device hardware"
    assert summary["stop"] == {"reason": "drive fault", "joint": "panda_joint5",
                               "detail": "panda_joint5 0x5000 device hardware", "quick": False, "signal": None}
    assert StopReason(summary["stop"]["reason"]) is StopReason.DRIVE_FAULT
    done = json.loads(json.dumps(_result(COMPLETED).summary(), default=float))
    assert done["stop_reason"] == "completed" and StopReason(done["stop"]["reason"]) is StopReason.COMPLETED


def test_a_signalled_quick_stop_records_its_signal_by_name():
    stop = Stop(StopReason.INTERRUPT, quick=True, signal=signal.SIGTERM)
    assert stop.record() == {"reason": "interrupt", "joint": None, "detail": "", "quick": True, "signal": "SIGTERM"}
    assert str(stop) == "interrupt; quick stop (second request)"
