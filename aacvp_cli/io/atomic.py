"""Atomic file writes: write to a temporary file in the same folder, then rename."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from aacvp_cli.errors import InputError


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    If the body raises, the temporary file is removed and ``path`` is untouched, so an
    interrupted run never leaves a truncated output behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def ensure_writable_dir(path: str | os.PathLike, option: str = "--run") -> Path:
    """Create ``path`` if needed and check a file can be written in it.

    Raises ``InputError`` (one sentence, suggesting ``option``: the CLI option that names
    the folder) when it cannot.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".aacvp-write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise InputError(
            f"Cannot write to the output folder {path} ({reason}); pass {option} DIR with a "
            "writable folder."
        ) from exc
    return path


class AtomicStream:
    """A binary file written in pieces that appears at ``path`` only when closed, with a count
    (or any header field) patched in at the end; ``abort`` leaves ``path`` as it was.

    Subclasses write with ``self._handle`` and give :meth:`close` the header patches.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.count = 0
        self._context = atomic_open(self.path, "wb")
        self._handle = self._context.__enter__()
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{type(self).__name__} is closed")

    def _finish(self, patches: list[tuple[int, bytes]]) -> int:
        """Write ``(offset, bytes)`` patches, move the file into place; returns the count."""
        if not self._closed:
            self._closed = True
            for offset, data in patches:
                self._handle.seek(offset)
                self._handle.write(data)
            self._handle.seek(0, os.SEEK_END)
            self._context.__exit__(None, None, None)
        return self.count

    def abort(self) -> None:
        """Drop the partial file (the target path is left as it was)."""
        if not self._closed:
            self._closed = True
            try:
                self._context.__exit__(RuntimeError, RuntimeError("aborted"), None)
            except RuntimeError:
                pass

    def close(self) -> int:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
