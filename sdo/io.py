"""Atomic file writes: the one helper every layer uses (the run store, datasets, priors, the report,
scripts and benchmarks). Standard library only, so ``analysis/`` may import it (``tests/test_imports.py``).

A reader sees the old file or the new one, never a mix: the data goes to a temp file beside the target
(``.<name>.<random><suffix>``), which replaces it with ``os.replace``; on any error the temp file is
removed and the target is left as it was."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import IO, Callable, Union

Data = Union[bytes, str, Callable[[IO[bytes]], None]]


def _file_mode() -> int:
    """What ``open(path, "w")`` would give a new file under this process's umask (mkstemp's temp files
    are 0600, which would leave a report unreadable to anyone else)."""
    m = os.umask(0)
    os.umask(m)
    return 0o666 & ~m


FILE_MODE = _file_mode()


def fsync_dir(d: str | os.PathLike) -> None:
    """fsync a directory (so a rename in it survives a power cut); a no-op where that is not possible."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, data: Data, *, durable: bool = False, mode: int = FILE_MODE,
                 suffix: str = ".tmp") -> Path:
    """Write ``data`` to ``path`` atomically; returns the path.

    ``data``: bytes, text (written as UTF-8) or a function that writes into the open binary file
    (``np.savez``, ``fig.savefig(f, format=...)``). ``durable``: fsync the file and its directory before
    returning (the run store, datasets, priors). ``mode``: the file's permission bits (default
    ``FILE_MODE``, those of a plain ``open()``, so run-store files, datasets, priors and reports all get
    the same; pass 0o600 for a private file). ``suffix``: of the temp file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    if durable:
        fsync_dir(path.parent)
    return path
