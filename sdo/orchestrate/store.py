"""The run store: one directory per run key, every write atomic (tmp + fsync + os.replace).

Layout of ``<store>/<key>/``::

    config.json      the run's identity document (kind, resolved config, condition, params, seed,
                     code version, input hashes) plus display fields (stage, study)
    status.json      {status: running|partial|done|failed, attempts, created, started, updated,
                      finished, host, pid, reason}
    checkpoints/     ckpt-<step>.npz | ckpt-<step>.bin (last two kept)
    metrics.jsonl    one JSON object a line: {"step": int, <name>: float, ...}
    results.json     what the stage function returned (JSON-able)
    artifacts/       files the stage wrote with write_artifact
    artifacts.json   {name: {sha256, size, log}} (log: also send to MLflow)
    progress.json    {done, total, info, time} (written by running tasks, read by the driver)
    mlflow.json      {run_id, synced: {metric: step}, params_logged, artifacts_logged, pending}

The store is the single source of truth: executors (and Ray workers on the same host) write it;
the driver reads it to plan and to sync MLflow.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

STATUS_FILE = "status.json"
RESULTS_FILE = "results.json"


# ------------------------------------------------------------------------------- atomic writes
def _fsync_dir(d: Path) -> None:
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


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never a mix."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True, allow_nan=True) + "\n").encode())


def read_json(path: str | os.PathLike, default: Any = None) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return default


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def now() -> float:
    return round(time.time(), 3)


# -------------------------------------------------------------------------------- checkpoints
def _flatten(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    if isinstance(tree, dict):
        out: dict[str, np.ndarray] = {}
        for k, v in tree.items():
            if not isinstance(k, str) or "/" in k:
                raise TypeError(f"checkpoint keys must be strings without '/': {k!r}")
            out.update(_flatten(v, f"{prefix}{k}/"))
        return out
    arr = np.asarray(tree)
    if arr.dtype == object:
        raise TypeError(f"checkpoint leaf {prefix[:-1]!r} is not numeric (pickle-free checkpoints only)")
    return {prefix[:-1]: arr}


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
    out: dict = {}
    for k, v in flat.items():
        cur = out
        parts = k.split("/")
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = v
    return out


class Checkpoints:
    """``save(step, obj)`` (bytes, or a nested dict of arrays, pickle-free), ``latest()``; keeps ``keep``."""

    def __init__(self, directory: Path, keep: int = 2):
        self.dir = Path(directory)
        self.keep = keep

    def _list(self) -> list[tuple[int, Path]]:
        if not self.dir.is_dir():
            return []
        out = []
        for p in self.dir.iterdir():
            if p.name.startswith("ckpt-") and p.suffix in (".npz", ".bin"):
                try:
                    out.append((int(p.stem.split("-", 1)[1]), p))
                except ValueError:
                    continue
        return sorted(out)

    def save(self, step: int, obj: Any) -> Path:
        step = int(step)
        if isinstance(obj, (bytes, bytearray, memoryview)):
            path, data = self.dir / f"ckpt-{step:012d}.bin", bytes(obj)
        else:
            flat = _flatten(obj if isinstance(obj, dict) else {"value": obj})
            buf = io.BytesIO()
            np.savez(buf, **{"__tree__" if not isinstance(obj, dict) else "__dict__": np.zeros(0)}, **flat)
            path, data = self.dir / f"ckpt-{step:012d}.npz", buf.getvalue()
        atomic_write_bytes(path, data)
        for _, old in self._list()[: -self.keep]:
            old.unlink(missing_ok=True)
        return path

    def _load(self, path: Path) -> Any:
        if path.suffix == ".bin":
            return path.read_bytes()
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files if k not in ("__tree__", "__dict__")}
            is_tree = "__tree__" in z.files
        return flat["value"] if is_tree else _unflatten(flat)

    def latest(self) -> tuple[int, Any] | None:
        for step, path in reversed(self._list()):
            try:
                return step, self._load(path)
            except Exception:  # unreadable file (should not happen with atomic writes): fall back
                continue
        return None

    def latest_step(self) -> int | None:
        lst = self._list()
        return lst[-1][0] if lst else None


# ---------------------------------------------------------------------------------- run dirs
class RunDir:
    """One run's directory in the store."""

    def __init__(self, root: Path, key: str):
        self.key = key
        self.path = Path(root) / key
        self.ckpt = Checkpoints(self.path / "checkpoints")

    # -- files
    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def artifacts_dir(self) -> Path:
        return self.path / "artifacts"

    def exists(self) -> bool:
        return (self.path / "config.json").is_file()

    def config(self) -> dict | None:
        return read_json(self.path / "config.json")

    def status(self) -> dict:
        return read_json(self.path / STATUS_FILE, {}) or {}

    def results(self) -> dict | None:
        return read_json(self.path / RESULTS_FILE)

    def artifacts(self) -> dict:
        return read_json(self.path / "artifacts.json", {}) or {}

    def progress(self) -> dict | None:
        try:
            return read_json(self.path / "progress.json")
        except (json.JSONDecodeError, OSError):
            return None

    def state(self) -> str:
        """todo | running | partial | done | failed (as the planner reports it)."""
        st = self.status().get("status")
        if st == "done" and (self.path / RESULTS_FILE).is_file():
            return "done"
        if st == "failed":
            return "failed"
        if st in ("running", "partial"):
            return "partial" if self.ckpt.latest_step() is not None else "todo"
        return "todo"

    # -- writes
    def init(self, config: dict) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        if not (self.path / "config.json").is_file():
            atomic_write_json(self.path / "config.json", config)

    def set_status(self, status: str, **extra) -> dict:
        st = self.status()
        t = now()
        st.setdefault("created", t)
        st.update(status=status, updated=t, host=socket.gethostname(), pid=os.getpid(), key=self.key)
        if status == "running":
            st["attempts"] = int(st.get("attempts", 0)) + 1
            st["started"] = t
            st.pop("reason", None)
            st.pop("finished", None)
        if status in ("done", "failed"):
            st["finished"] = t
        st.update(extra)
        atomic_write_json(self.path / STATUS_FILE, st)
        return st

    def truncate_metrics(self, upto_step: int | None) -> None:
        """Keep only complete metric lines with step <= ``upto_step`` (all dropped if None)."""
        p = self.metrics_path
        if not p.exists():
            return
        keep = []
        for line in p.read_bytes().split(b"\n"):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # torn last line from a crash
            if upto_step is not None and int(rec.get("step", -1)) <= upto_step:
                keep.append(line)
        atomic_write_bytes(p, b"".join(l + b"\n" for l in keep))

    def append_metrics(self, step: int, metrics: dict) -> None:
        rec = {"step": int(step)}
        for k, v in metrics.items():
            if k == "step":
                continue
            rec[str(k)] = float(v)
        line = json.dumps(rec, sort_keys=True) + "\n"
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.metrics_path, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def read_metrics(self) -> list[dict]:
        p = self.metrics_path
        if not p.exists():
            return []
        out = []
        for line in p.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def write_artifact(self, name: str, data: bytes | str | os.PathLike, log: bool = False) -> Path:
        if "/" in name or name.startswith(".") or not name:
            raise ValueError(f"artifact name {name!r} must be a plain file name")
        if isinstance(data, (bytes, bytearray)):
            blob = bytes(data)
        elif isinstance(data, str) and not os.path.exists(data):
            blob = data.encode()
        else:
            blob = Path(data).read_bytes()
        dest = self.artifacts_dir / name
        atomic_write_bytes(dest, blob)
        table = self.artifacts()
        table[name] = {"sha256": hashlib.sha256(blob).hexdigest(), "size": len(blob), "log": bool(log)}
        atomic_write_json(self.path / "artifacts.json", table)
        return dest

    def verify_artifacts(self) -> list[str]:
        """Names of artifacts whose file is missing or whose sha256 differs from artifacts.json."""
        bad = []
        for name, meta in self.artifacts().items():
            p = self.artifacts_dir / name
            if not p.is_file() or sha256_file(p) != meta["sha256"]:
                bad.append(name)
        return bad

    def write_results(self, results: dict) -> None:
        atomic_write_json(self.path / RESULTS_FILE, results)

    def write_progress(self, done: float, total: float | None, info: dict) -> None:
        atomic_write_json(self.path / "progress.json", {"done": done, "total": total, "info": info, "time": now()})

    def results_hash(self) -> str:
        """sha256 over results.json and the artifact checksums (what downstream runs consume)."""
        h = hashlib.sha256()
        h.update((self.path / RESULTS_FILE).read_bytes())
        h.update(json.dumps({k: v["sha256"] for k, v in self.artifacts().items()}, sort_keys=True).encode())
        return h.hexdigest()


class RunStore:
    def __init__(self, root: str | os.PathLike = "runs"):
        self.root = Path(root).resolve()

    def run(self, key: str) -> RunDir:
        return RunDir(self.root, key)

    def keys(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and (p / "config.json").is_file())

    # stop flag shared with worker processes (Ctrl-C on the driver)
    @property
    def stop_file(self) -> Path:
        return self.root / ".stop"

    def request_stop(self) -> None:
        atomic_write_bytes(self.stop_file, str(os.getpid()).encode())

    def clear_stop(self) -> None:
        self.stop_file.unlink(missing_ok=True)
