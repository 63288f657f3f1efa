"""``--code DIR|ARCHIVE``: run a script with another ``sdo/`` than this checkout's (a pinned study).

A run's key includes the code version (a hash of ``sdo/``), so re-evaluating or re-analysing the
runs of a study pinned to an older commit needs that commit's ``sdo/``. A script calls
:func:`use_code` before it imports ``sdo``: it looks for ``--code`` on the command line and puts that
``sdo/`` first on ``sys.path``, ahead of this checkout (``analysis/`` still comes from the checkout).
``ARCHIVE`` is a ``sdo-<commit>.tar.gz`` as ``scripts/study_code.sh`` makes it (for example
``reports/paper_gpu/sdo-d3be9ecc5cb4.tar.gz``); it is unpacked into a temporary folder that is removed
at exit. The code version the runs are matched against is then the hash of that ``sdo/``, so
``SDO_CODE_VERSION`` is not needed. Bad input exits with a one-line error and code 2.
"""
from __future__ import annotations

import atexit
import shutil
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_CHOSEN: dict[str, Path] = {}  # --code value -> the folder it was unpacked or resolved to


def _fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def code_arg(argv: list[str]) -> str | None:
    """The value of ``--code`` in ``argv`` (``--code X`` or ``--code=X``), or None."""
    for i, a in enumerate(argv):
        if a == "--code":
            if i + 1 >= len(argv) or argv[i + 1].startswith("--"):
                _fail("--code: needs a folder holding sdo/ or a sdo-*.tar.gz archive")
            return argv[i + 1]
        if a.startswith("--code="):
            return a.split("=", 1)[1]
    return None


def _unpack(archive: Path) -> Path:
    tmp = Path(tempfile.mkdtemp(prefix="sdo-code-"))
    atexit.register(shutil.rmtree, tmp, True)
    try:
        with tarfile.open(archive, "r:*") as tf:
            members = tf.getmembers()
            if not members or any(not (m.name == "sdo" or m.name.startswith("sdo/")) or ".." in Path(m.name).parts
                                  or not (m.isfile() or m.isdir()) for m in members):
                _fail(f"--code: {archive} is not an archive of sdo/ alone (as scripts/study_code.sh makes)")
            if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4
                tf.extractall(tmp, filter="data")
            else:
                tf.extractall(tmp)  # members checked above: plain files and folders under sdo/
    except (OSError, tarfile.TarError) as e:
        _fail(f"--code: {archive}: cannot unpack ({e})")
    return tmp


def code_root(value: str) -> Path:
    """The folder whose ``sdo/`` ``--code value`` names (an archive is unpacked first)."""
    p = Path(value)
    if not p.exists():
        _fail(f"--code: {p} does not exist")
    root = _unpack(p) if p.is_file() else p.resolve()
    if not (root / "sdo" / "__init__.py").is_file():
        _fail(f"--code: {p} holds no sdo/__init__.py")
    return root


def use_code(argv: list[str] | None = None) -> Path:
    """Put this checkout, then ``--code``'s ``sdo/`` (if given) ahead of it, first on ``sys.path``.

    Returns the folder ``sdo`` will be imported from. Fails if ``sdo`` is already imported from
    elsewhere (a script must call this before its first ``sdo`` import)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    value = code_arg(sys.argv[1:] if argv is None else argv)
    if value is None:
        root = ROOT
    elif value in _CHOSEN:
        root = _CHOSEN[value]
    else:
        root = _CHOSEN[value] = code_root(value)
        sys.path.insert(0, str(root))
    loaded = sys.modules.get("sdo")
    if loaded is not None and getattr(loaded, "__file__", None):
        have = Path(loaded.__file__).resolve().parents[1]
        if have != root.resolve():
            _fail(f"--code: sdo is already imported from {have}; give --code on the command line")
    return root
