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


class DemoFormatError(InputError):
    """A demonstration file breaks ../shared/spec/formats.md.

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


class LabelError(InputError):
    """A contact label does not parse or names a feature the task does not have."""

    def __init__(self, label: str, reason: str):
        self.label, self.reason = label, reason
        super().__init__(f"label {label!r}: {reason}")


class SimulationError(PbdError):
    """The demonstration simulator could not carry out a strategy (e.g. it jammed)."""
