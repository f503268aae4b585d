"""The one place that touches the file system for :mod:`aracmm.io`: reading a whole file,
writing one atomically, and turning every problem into a one-line :class:`FileFormatError`.

The format modules (:mod:`~aracmm.io.stl`, :mod:`~aracmm.io.ply`, :mod:`~aracmm.io.points`,
:mod:`~aracmm.io.ds`) convert between bytes and arrays; their ``read_*`` / ``write_*`` wrappers
call :func:`read_bytes` and :func:`write_bytes` here.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO

from aracmm.errors import AracmmError

#: A file's path, or the name shown in error messages for bytes that came from elsewhere.
Source = str | os.PathLike[str]


class FileFormatError(AracmmError):
    """A file is missing, empty, truncated, malformed or of the wrong kind (names the file)."""


class FileWriteError(FileFormatError, OSError):
    """A file could not be written (a full disk, a read-only folder, a name too long): one line
    naming the file; still an :class:`OSError` for callers that catch those."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "cannot write"


def fail(source: Source, problem: str) -> FileFormatError:
    """The error for ``problem`` with the file: ``"<path>: <problem>"`` (to raise)."""
    return FileFormatError(f"{os.fspath(source)}: {problem}")


def read_bytes(path: Source) -> bytes:
    """The whole content of the file at ``path``; a :class:`FileFormatError` when it is a
    directory, missing, unreadable or empty."""
    p = Path(path)
    try:
        if p.is_dir():
            raise fail(path, "is a directory, not a file")
        data = p.read_bytes()
    except FileNotFoundError:
        raise fail(path, "no such file") from None
    except PermissionError:
        raise fail(path, "permission denied") from None
    except OSError as exc:
        raise fail(path, f"cannot read ({exc.strerror or exc})") from None
    if not data:
        raise fail(path, "file is empty")
    return data


def current_umask() -> int:
    """The process's file mode creation mask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _new_file_mode(target: Path) -> int:
    """The mode a rewritten ``target`` gets: its own if it exists (an overwrite keeps it),
    else what a plain ``open(path, "w")`` would give (0666 less the umask)."""
    try:
        return os.stat(target).st_mode & 0o7777
    except OSError:
        return 0o666 & ~current_umask()


def atomic_write(path: Source, write: Callable[[IO[bytes]], None]) -> None:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it, then rename it over
    ``path``. On any error the temporary file is removed and ``path`` is left untouched. The
    file gets the mode of the one it replaces, or a new file's mode under the umask (not
    ``mkstemp``'s 0600). An OS error (a full disk, a read-only folder) is a
    :class:`FileFormatError` naming ``path``."""
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise fail(path, f"cannot write: directory {os.fspath(directory)!r} does not exist")
    mode = _new_file_mode(target)
    import tempfile  # here: it costs every command's start-up, and only writing needs it

    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise FileWriteError(f"{os.fspath(path)}: cannot write: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, AracmmError):
            raise FileWriteError(
                f"{os.fspath(path)}: cannot write: {exc.strerror or exc}"
            ) from None
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable (not on every OS)
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def write_bytes(path: Source, payload: bytes) -> None:
    """Write ``payload`` to ``path`` atomically (see :func:`atomic_write`)."""

    def write(f: IO[bytes]) -> None:
        f.write(payload)

    atomic_write(path, write)
