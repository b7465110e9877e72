"""Atomic file writes: after a write, a file holds either its previous content or all of its new
content, never a part; every file the product writes goes through here.

Method: the content goes to a temporary file in the target's own directory (``.NAME.XXXX.tmp``:
the same file system, so a rename is atomic), which is flushed and fsync'ed; then it is renamed
onto the target (``os.replace``) and the directory is fsync'ed, so that the rename survives a
power cut. A writer that raises midway, or a process killed midway (SIGKILL, power), leaves the
target as it was; after a kill the temporary can stay behind (a hidden ``.tmp`` file, which no
reader takes for a file of the product's).

Several files at once (a CSV and its JSON sidecar): every temporary is written completely
first, then they are renamed in the order given -- the CSV, then the sidecar, which completes
the pair (readers start at the sidecar). Only a kill between two renames, a few microseconds,
can leave a new CSV beside the old sidecar; the demonstration and trajectory readers then
reject the pair by its ``samples`` count.

``exclusive=True`` never replaces: each temporary is hard-linked to its target name, which fails
with FileExistsError when the name is taken (also when another process takes it at the same
moment); targets linked before the failure are removed again, so nothing is left half-done.
Files get the permissions an ordinary ``open(path, "w")`` would give (0666 less the umask).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

# The process's umask, read once (os.umask can only be read by setting it).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@contextlib.contextmanager
def replacing(*paths: str | Path, binary: bool = False, exclusive: bool = False) -> Iterator[list[IO]]:
    """Open one temporary per target path; yields the open files (text: UTF-8, no newline
    translation; ``binary=True``: bytes). When the block ends normally every target becomes its
    temporary's content (see the module docstring for the order and ``exclusive``); when it
    raises, no target is touched and the temporaries are removed. Parent directories are made."""
    targets = [Path(p) for p in paths]
    temps: list[str] = []
    files: list[IO] = []
    done = False
    try:
        for target in targets:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
            temps.append(tmp)
            os.fchmod(fd, 0o666 & ~_UMASK)
            files.append(os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8", newline=""))
        yield files
        for fh in files:
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
        _commit(targets, temps, exclusive)
        done = True
    finally:
        for fh in files:
            fh.close()
        if not done:
            for tmp in temps:
                _remove(tmp)
    for directory in {t.parent for t in targets}:
        _fsync_dir(directory)


def _commit(targets: list[Path], temps: list[str], exclusive: bool) -> None:
    if not exclusive:
        for target, tmp in zip(targets, temps):
            os.replace(tmp, target)
        return
    linked: list[Path] = []
    try:
        for target, tmp in zip(targets, temps):
            os.link(tmp, target)
            linked.append(target)
    except FileExistsError:
        for target in linked:
            _remove(str(target))
        raise
    for tmp in temps:
        _remove(tmp)


def write_text(path: str | Path, text: str, exclusive: bool = False) -> Path:
    """Write text (UTF-8) to path atomically; returns the path."""
    with replacing(path, exclusive=exclusive) as (fh,):
        fh.write(text)
    return Path(path)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write bytes to path atomically; returns the path."""
    with replacing(path, binary=True) as (fh,):
        fh.write(data)
    return Path(path)
