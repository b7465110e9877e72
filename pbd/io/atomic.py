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
moment, or a dangling symbolic link has it); targets linked before the failure are removed
again, so nothing is left half-done. Where the file system has no hard links (FAT, exFAT, some
network shares), the name is reserved by an exclusive create (O_CREAT | O_EXCL, as exclusive)
and the temporary renamed onto the reservation once every target is reserved.
Files get the permissions an ordinary ``open(path, "w")`` would give (0666 less the umask).

Content is never lost to a failed rename: when every temporary is written but putting them in
place fails (other than a taken name), the temporaries are kept and a WriteError names them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from pbd.errors import PbdError
from pbd.exits import signals_to

# The process's umask, read once (os.umask can only be read by setting it).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: str | Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


class WriteError(PbdError):
    """Written content could not be put in place; kept: the temporaries that still hold it."""

    def __init__(self, targets, kept: list[str], exc: OSError):
        self.kept = kept
        names = ", ".join(str(t) for t in targets)
        super().__init__(f"could not write {names} ({type(exc).__name__}: {exc}); the content is kept in "
                         + ", ".join(kept))


@contextlib.contextmanager
def uninterrupted() -> Iterator[None]:
    """Hold SIGINT and SIGTERM off for the block (main thread only): one that arrives meanwhile
    is raised again, to the handler it would have gone to, once the block has ended -- so that a
    Ctrl-C does not remove the only copy of content that is being written."""
    held: list[int] = []
    try:
        with signals_to(held.append):
            yield
    finally:
        for s in dict.fromkeys(held):
            signal.raise_signal(s)


@contextlib.contextmanager
def replacing(*paths: str | Path, binary: bool = False, exclusive: bool = False) -> Iterator[list[IO]]:
    """Open one temporary per target path; yields the open files (text: UTF-8, no newline
    translation; ``binary=True``: bytes). When the block ends normally every target becomes its
    temporary's content (see the module docstring for the order and ``exclusive``); when it
    raises, no target is touched and the temporaries are removed. Parent directories are made."""
    targets = [Path(p) for p in paths]
    temps: list[str] = []
    files: list[IO] = []
    done = kept = False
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
        try:
            _commit(targets, temps, exclusive)
        except FileExistsError:
            raise
        except OSError as exc:
            kept = True
            raise WriteError(targets, [t for t in temps if os.path.lexists(t)], exc) from exc
        done = True
    finally:
        for fh in files:
            fh.close()
        if not done and not kept:
            for tmp in temps:
                _remove(tmp)
    for directory in {t.parent for t in targets}:
        _fsync_dir(directory)


def _commit(targets: list[Path], temps: list[str], exclusive: bool) -> None:
    if not exclusive:
        for target, tmp in zip(targets, temps):
            os.replace(tmp, target)
        return
    claimed: list[tuple[Path, bool]] = []  # (target, linked: else reserved, empty)
    try:
        for target, tmp in zip(targets, temps):
            claimed.append((target, _claim(tmp, target)))
    except OSError:
        for target, _ in claimed:
            _remove(target)
        raise
    pending = [target for target, linked in claimed if not linked]
    try:
        for (target, linked), tmp in zip(claimed, temps):
            if not linked:
                os.replace(tmp, target)
                pending.remove(target)
    except OSError:
        for target in pending:  # the empty reservations; the content stays in the temporaries
            _remove(target)
        raise
    for (_, linked), tmp in zip(claimed, temps):
        if linked:
            _remove(tmp)


def _claim(tmp: str, target: Path) -> bool:
    """Take the name `target` for `tmp` unless it is taken (FileExistsError): a hard link (True),
    or, where the file system has none, an empty file created exclusively (False)."""
    try:
        os.link(tmp, target)
        return True
    except FileExistsError:
        raise
    except OSError:  # no hard links here (EPERM on FAT/exFAT, ENOTSUP, ...): reserve the name
        os.close(os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        return False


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
