"""The project's exceptions: one root, subclasses that carry what went wrong and where."""

from __future__ import annotations


class PbdError(Exception):
    """Root of every error the pbd stack raises on purpose.

    The command line turns any PbdError into one line on stderr and an exit code
    (``exit_code``: 2 for bad input, 1 for a failed stage).
    """

    exit_code = 1


class InputError(PbdError):
    """Bad input from a user or a file: the command line exits with code 2."""

    exit_code = 2


class ConfigError(InputError):
    """A configuration file (task, robot, drives) is missing, malformed or inconsistent."""


class FileFormatError(InputError):
    """A file at the project's edge breaks ../shared/spec/formats.md.

    path: the file; line: 1-based line in the file (None for the sidecar or the whole file);
    column: the CSV column concerned (None if not column-specific); reason: why it is rejected.
    """

    def __init__(self, path: str, reason: str, line: int | None = None, column: str | None = None):
        self.path, self.reason, self.line, self.column = str(path), reason, line, column
        where = self.path
        if line is not None:
            where += f":{line}"
        if column is not None:
            where += f": column '{column}'"
        super().__init__(f"{where}: {reason}")


class DemoFormatError(FileFormatError):
    """A demonstration file (pbd-demo/1) is malformed."""


class TrajectoryFormatError(FileFormatError):
    """A joint trajectory file (pbd-trajectory/1) is malformed."""


class PlanFormatError(FileFormatError):
    """A plan file (pbd-plan/1) is malformed."""


class LabelError(InputError):
    """A contact label does not parse or names a feature the task does not have."""

    def __init__(self, label: str, reason: str):
        self.label, self.reason = label, reason
        super().__init__(f"label {label!r}: {reason}")


class SimulationError(PbdError):
    """The demonstration simulator could not carry out a strategy (e.g. it jammed)."""


class WedgedError(SimulationError):
    """No configuration satisfies the contacts: the spindle is wedged between the supports."""


class SeatingError(PbdError):
    """No seating press for the goal: reason, why."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(f"the seating press: {reason}")


class RetargetError(InputError):
    """The plan cannot be carried out by the robot as configured (placement, grasp, limits).

    index: the first bad C-space waypoint (0-based, of the resampled command path);
    q: its C-space configuration (y [m], z [m], theta [rad], delta [m]); reason: why.
    """

    def __init__(self, index: int, q, reason: str):
        self.index, self.q, self.reason = int(index), tuple(float(v) for v in q), reason
        y, z, theta, delta = self.q
        super().__init__(f"waypoint {self.index} (y={y:.4f} m, z={z:.4f} m, theta={theta:.4f} rad, "
                         f"delta={delta:.4f} m): {reason}")


class LimitViolation(PbdError):
    """A value breaks a limit: joint, the value and the limit carry what and by how much."""

    def __init__(self, what: str, joint: str, value: float, limit: float, where: str = ""):
        self.what, self.joint, self.value, self.limit = what, joint, float(value), float(limit)
        at = f" at {where}" if where else ""
        super().__init__(f"{joint}: {what} {self.value:.6g} beyond the limit {self.limit:.6g}{at}")
