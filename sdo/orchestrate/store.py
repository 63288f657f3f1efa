"""The run store: one directory per run key, every write atomic (tmp + fsync + os.replace).

Layout of ``<store>/<key>/``::

    config.json      the run's identity document (kind, resolved config, condition, params, seed,
                     code version, input hashes) plus display fields (stage, study)
    status.json      {status: running|partial|done|failed, attempts, created, started, updated,
                      finished, host, pid, reason, results_sha256, artifacts_sha256 (when done),
                      history: one entry an attempt {attempt, started, host, pid, resumed_from, ended,
                      status, reached and sps (its last progress report), and what the stage noted,
                      e.g. device}}
    inputs.json      {upstream run key: its results_hash} as read when this run started
    checkpoints/     ckpt-<step>.npz (zip CRCs) | ckpt-<step>.bin (sha256 footer); last two kept;
                     an unreadable one is moved to checkpoints/bad/
    metrics.jsonl    one JSON object a line: {"step": int, <name>: float, ...}
    results.json     what the stage function returned (JSON-able)
    artifacts/       files the stage wrote with write_artifact
    artifacts.json   {name: {sha256, size, log}} (log: also send to MLflow)
    progress.json    {done, total, info, time} (written by running tasks, read by the driver)
    mlflow.json      {run_id, synced: {metric: step}, params_logged, artifacts_logged, pending}

The store is the single source of truth: executors (and Ray workers on the same host) write it;
the driver reads it to plan and to sync MLflow. One driver at a time (:class:`StoreLock` on
``<store>/.lock``).

Integrity: what is read is checked. ``config.json`` must hash to the run key, ``results.json`` and
``artifacts.json`` to the checksums that ``status.json`` recorded when the run finished, and every
artifact to its sha256 and size in ``artifacts.json``. A run that fails a check is *corrupt*
(:meth:`RunDir.problems` says which file and why): the planner redoes it (its old directory is moved
to ``<store>/.quarantine/``) and the runs that consumed it are redone when its new results differ.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import re
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from sdo.io import atomic_write, fsync_dir

from .spec import sha256_json  # the same canonical JSON as run keys

STATUS_FILE = "status.json"
RESULTS_FILE = "results.json"
PRUNED_FILE = "pruned.json"
KEY_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # run keys are 16 hex digits; never a path
IDENTITY_FIELDS = ("kind", "config", "condition", "params", "seed", "code_version", "inputs")


class StoreError(Exception):
    """A file of the store is unreadable or fails its check; ``str()`` is one line naming the file."""

    def __init__(self, path: str | os.PathLike, message: str):
        self.path = Path(path)
        self.message = " ".join(str(message).split())
        super().__init__(f"{self.path}: {self.message}")


# ------------------------------------------------------------------------------- atomic writes
def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never a mix (and
    fsync'd: a run's files survive a power cut)."""
    atomic_write(path, data, durable=True)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True, allow_nan=True) + "\n").encode())


def read_json(path: str | os.PathLike, default: Any = None) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return default


def read_json_checked(path: str | os.PathLike, default: Any = None, kind: type | None = dict) -> Any:
    """``read_json`` that raises :class:`StoreError` naming the file when it is unreadable, not
    JSON, or (``kind``) not of the expected type."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return default
    except OSError as e:
        raise StoreError(path, f"cannot read: {e.strerror or type(e).__name__}") from None
    try:
        obj = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(path, f"not valid JSON ({e.__class__.__name__}: {str(e).split(':')[0]}); "
                               f"the file is corrupt or truncated") from None
    if kind is not None and not isinstance(obj, kind):
        raise StoreError(path, f"expected a JSON {kind.__name__}, found {type(obj).__name__}")
    return obj


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_VERIFIED: dict[tuple, str] = {}  # (path, size, mtime_ns, inode, ctime_ns) -> sha256, this process


def sha256_file_cached(path: Path) -> str:
    """sha256 of a file, remembered in this process while its size, mtime, ctime and inode stay."""
    st = path.stat()
    k = (str(path), st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns)
    h = _VERIFIED.get(k)
    if h is None:
        h = _VERIFIED[k] = sha256_file(path)
    return h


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


_CKPT_MAGIC = b"SDOCKv1\x00"  # .bin checkpoints end with MAGIC + sha256(payload) (40 bytes)


class CheckpointError(ValueError):
    pass


class Checkpoints:
    """``save(step, obj)`` (bytes, or a nested dict of arrays, pickle-free), ``latest()``; keeps ``keep``.

    Every checkpoint is checked when read (``.bin``: a sha256 footer; ``.npz``: the zip's CRCs).
    :meth:`usable_step` moves unreadable ones to ``bad/`` so that ``latest_step()`` and ``latest()``
    agree on the checkpoint a run resumes from."""

    def __init__(self, directory: Path, keep: int = 2):
        self.dir = Path(directory)
        self.keep = keep

    def files(self) -> list[tuple[int, Path]]:
        """``[(step, path)]`` of the checkpoint files, oldest first (readable or not)."""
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
            payload = bytes(obj)
            path, data = self.dir / f"ckpt-{step:012d}.bin", payload + _CKPT_MAGIC + hashlib.sha256(payload).digest()
        else:
            flat = _flatten(obj if isinstance(obj, dict) else {"value": obj})
            buf = io.BytesIO()
            np.savez(buf, **{"__tree__" if not isinstance(obj, dict) else "__dict__": np.zeros(0)}, **flat)
            path, data = self.dir / f"ckpt-{step:012d}.npz", buf.getvalue()
        atomic_write_bytes(path, data)
        for _, old in self.files()[: -self.keep]:
            old.unlink(missing_ok=True)
        return path

    def read(self, path: Path) -> Any:
        """One checkpoint file's content (raises on a torn or corrupt file)."""
        if path.suffix == ".bin":
            data = path.read_bytes()
            if len(data) >= 40 and data[-40:-32] == _CKPT_MAGIC:
                payload = data[:-40]
                if hashlib.sha256(payload).digest() != data[-32:]:
                    raise CheckpointError(f"{path}: checksum mismatch")
                return payload
            return data  # written before checkpoints carried a checksum
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files if k not in ("__tree__", "__dict__")}
            is_tree = "__tree__" in z.files
        return flat["value"] if is_tree else _unflatten(flat)

    def latest(self) -> tuple[int, Any] | None:
        for step, path in reversed(self.files()):
            try:
                return step, self.read(path)
            except Exception:  # noqa: BLE001 - unreadable (torn, bit rot): fall back to the previous one
                continue
        return None

    def usable_step(self) -> tuple[int | None, list[str]]:
        """The newest checkpoint that reads back intact; unreadable newer ones are moved to ``bad/``.
        Returns ``(step or None, ["file: why", ...] for each one set aside)``."""
        set_aside = []
        for step, path in reversed(self.files()):
            try:
                self.read(path)
                return step, set_aside
            except Exception as e:  # noqa: BLE001
                why = str(e).split(": ")[-1] if str(e) else type(e).__name__
                bad = self.dir / "bad"
                bad.mkdir(exist_ok=True)
                os.replace(path, bad / f"{path.name}.{int(time.time())}")
                set_aside.append(f"{path}: unreadable checkpoint ({type(e).__name__}: {why}); set aside")
        return None, set_aside

    def latest_step(self) -> int | None:
        lst = self.files()
        return lst[-1][0] if lst else None


# ---------------------------------------------------------------------------------- run dirs
class RunDir:
    """One run's directory in the store."""

    def __init__(self, root: Path, key: str):
        if not isinstance(key, str) or not KEY_RE.match(key):
            raise StoreError(Path(root), f"invalid run key {key!r} (a run key is a plain name, never a path)")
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
        return read_json_checked(self.path / "config.json")

    def status(self) -> dict:
        return read_json_checked(self.path / STATUS_FILE, {}) or {}

    def results(self) -> dict | None:
        return read_json_checked(self.path / RESULTS_FILE)

    def artifacts(self) -> dict:
        table = read_json_checked(self.path / "artifacts.json", {}) or {}
        for name, meta in table.items():
            if not isinstance(meta, dict) or not isinstance(meta.get("sha256"), str) or "/" in name:
                raise StoreError(self.path / "artifacts.json", f"entry {name!r} is malformed")
        return table

    def _safe_status(self) -> dict:
        try:
            return self.status()
        except StoreError:
            return {}

    def problems(self, deep: bool = True, cached: bool = True) -> list[str]:
        """What is wrong with this run's files, one ``path: message`` each (empty: all checks pass).

        Checked: every JSON file parses; ``config.json`` hashes to the run key; for a finished run,
        ``results.json`` and ``artifacts.json`` match the checksums recorded when it finished, and
        (``deep``) every artifact its recorded size and sha256 (``cached``: remembered per file
        stat in this process)."""
        out: list[str] = []
        try:
            st = self.status()
        except StoreError as e:
            return [str(e)]
        try:
            cfg = self.config()
            if cfg is not None and all(k in cfg for k in IDENTITY_FIELDS):

                if sha256_json({k: cfg[k] for k in IDENTITY_FIELDS})[:16] != self.key:
                    out.append(f"{self.path / 'config.json'}: does not hash to the run key {self.key} (edited or corrupt)")
        except StoreError as e:
            out.append(str(e))
        except (TypeError, ValueError) as e:
            out.append(f"{self.path / 'config.json'}: not an identity document ({e})")
        if st.get("status") != "done":
            return out
        for fname, rec in ((RESULTS_FILE, "results_sha256"), ("artifacts.json", "artifacts_sha256")):
            p = self.path / fname
            if not p.is_file():
                continue  # done without results.json plans as todo (state())
            try:
                read_json_checked(p)
            except StoreError as e:
                out.append(str(e))
                continue
            if st.get(rec) and sha256_file(p) != st[rec]:
                out.append(f"{p}: sha256 differs from the one recorded when the run finished (edited or corrupt)")
        if deep:
            try:
                table = self.artifacts()
                pruned = self.pruned()
            except StoreError as e:
                return out + [str(e)]
            for name, meta in table.items():
                p = self.artifacts_dir / name
                if not p.is_file():
                    if pruned.get(name) != meta["sha256"]:
                        out.append(f"{p}: artifact missing")
                    continue
                size = p.stat().st_size
                if "size" in meta and size != meta["size"]:
                    out.append(f"{p}: size {size} differs from the recorded {meta['size']} (truncated or corrupt)")
                    continue
                h = sha256_file_cached(p) if cached else sha256_file(p)
                if h != meta["sha256"]:
                    out.append(f"{p}: sha256 differs from artifacts.json (corrupt)")
        return out

    def pruned(self) -> dict:
        """``{artifact name: sha256}`` of the artifacts a copy of this store left out on purpose
        (``pruned.json``, written by ``scripts/gpu_take_in.sh`` into the committed study store, whose
        trained policies stay behind). A finished run missing only those is still done; its results
        are whole, and what needs the file itself (``scripts/reevaluate.py``) says it is not there."""
        table = read_json_checked(self.path / PRUNED_FILE, {}) or {}
        if not isinstance(table, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in table.items()):
            raise StoreError(self.path / PRUNED_FILE, "must map artifact names to sha256 strings")
        return table

    def consumed(self) -> dict | None:
        """``{upstream key: results_hash}`` recorded when this run started (None: not recorded)."""
        try:
            return read_json_checked(self.path / "inputs.json")
        except StoreError:
            return None

    def progress(self) -> dict | None:
        try:
            return read_json(self.path / "progress.json")
        except (json.JSONDecodeError, OSError):
            return None

    def state(self, deep: bool = True) -> str:
        """todo | partial | done | failed | corrupt (as the planner reports it; ``problems()`` says
        why a run is corrupt)."""
        if not self.path.is_dir():
            return "todo"
        if self.problems(deep=deep):
            return "corrupt"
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
        st = self._safe_status()
        t = now()
        st.setdefault("created", t)
        history = st.get("history") if isinstance(st.get("history"), list) else []
        if history and isinstance(history[-1], dict) and "ended" not in history[-1]:
            # the running attempt ends here; one that is still open when the next starts was killed
            # unseen, and its last progress report (or status update) is the latest time it is known
            # to have lived
            prog = self.progress() or {}
            if status == "running":
                seen = [st.get("updated"), prog.get("time")]
                seen = [x for x in seen if isinstance(x, (int, float)) and x >= history[-1].get("started", 0)]
                history[-1].update(ended=max(seen) if seen else history[-1].get("started", t), status="killed")
            else:
                history[-1].update(ended=t, status=status)
            # how far this attempt got and how fast, from its last progress report (a killed attempt's
            # rate is known only here: results.json's sps_aggregate is the finishing process's)
            p_t = prog.get("time")
            if isinstance(p_t, (int, float)) and p_t >= history[-1].get("started", 0):
                info = prog.get("info") if isinstance(prog.get("info"), dict) else {}
                if isinstance(prog.get("done"), (int, float)):
                    history[-1]["reached"] = prog["done"]
                if isinstance(info.get("sps"), (int, float)):
                    history[-1]["sps"] = float(info["sps"])
        st.update(status=status, updated=t, host=socket.gethostname(), pid=os.getpid(), key=self.key)
        if status == "running":
            st["attempts"] = int(st.get("attempts", 0)) + 1
            st["started"] = t
            st.pop("reason", None)
            st.pop("finished", None)
            history.append({"attempt": st["attempts"], "started": t, "host": socket.gethostname(),
                            "pid": os.getpid(), "resumed_from": extra.get("resumed_from")})
        st["history"] = history
        if status in ("done", "failed"):
            st["finished"] = t
        if status == "done":  # what later reads check results.json and artifacts.json against
            for fname, rec in ((RESULTS_FILE, "results_sha256"), ("artifacts.json", "artifacts_sha256")):
                p = self.path / fname
                st[rec] = sha256_file(p) if p.is_file() else None
        else:
            st.pop("results_sha256", None)
            st.pop("artifacts_sha256", None)
        st.update(extra)
        atomic_write_json(self.path / STATUS_FILE, st)
        return st

    def note_attempt(self, **fields) -> None:
        """Add ``fields`` (JSON-able) to the running attempt's entry of status.json's ``history``
        (what only the stage knows, e.g. the device it runs on). No-op when no attempt is running."""
        st = self._safe_status()
        history = st.get("history")
        if st.get("status") != "running" or not isinstance(history, list) or not history:
            return
        history[-1].update(fields)
        atomic_write_json(self.path / STATUS_FILE, st)

    def history(self) -> list[dict]:
        """status.json's attempts, oldest first ([] for a run stored before the history was kept)."""
        h = self._safe_status().get("history")
        return [e for e in h if isinstance(e, dict)] if isinstance(h, list) else []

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

    def quarantine(self, store_root: Path) -> Path | None:
        """Move this run's directory to ``<store>/.quarantine/<key>.<time>`` (kept for inspection);
        the run starts afresh."""
        if not self.path.exists():
            return None
        q = Path(store_root) / ".quarantine"
        q.mkdir(parents=True, exist_ok=True)
        dest = q / f"{self.key}.{time.strftime('%Y%m%dT%H%M%S')}.{os.getpid()}"
        os.replace(self.path, dest)
        fsync_dir(self.path.parent)
        return dest

    def results_hash(self) -> str:
        """sha256 over results.json and the artifact checksums (what downstream runs consume)."""
        h = hashlib.sha256()
        h.update((self.path / RESULTS_FILE).read_bytes())
        h.update(json.dumps({k: v["sha256"] for k, v in self.artifacts().items()}, sort_keys=True).encode())
        return h.hexdigest()


class RunStore:
    def __init__(self, root: str | os.PathLike = "runs"):
        self.root = Path(root).resolve()
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(self.root, "the run store must be a directory, this is a file")

    def lock(self, wait: bool = False, on_wait=None) -> "StoreLock":
        return StoreLock(self.root / ".lock").acquire(wait=wait, on_wait=on_wait)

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


# ----------------------------------------------------------------------------------- the lock
class StoreBusy(Exception):
    """Another live process holds the lock; ``str()`` says who (one line)."""


class StoreLock:
    """An exclusive ``fcntl.flock`` on a file, held while the object lives (or until ``release``).

    The file records ``pid host since``; the kernel drops the lock when its process dies, so a lock
    left by a dead process (or a crashed machine's file) never blocks: it is simply taken over."""

    def __init__(self, path: str | os.PathLike, what: str | None = None):
        self.path = Path(path)
        self.what = what or f"store {display(self.path.parent)}"
        self.fd: int | None = None

    def holder(self) -> str:
        try:
            info = json.loads(self.path.read_text() or "{}")
        except (OSError, json.JSONDecodeError):
            info = {}
        if not info:
            return "another process"
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
        return f"pid {info.get('pid', '?')} on {info.get('host', '?')} since {since}"

    def acquire(self, wait: bool = False, on_wait=None, poll: float = 0.2) -> "StoreLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        told = False
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as e:
                    if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                        raise
                    msg = f"{self.what} is in use by {self.holder()}"
                    if not wait:
                        raise StoreBusy(msg + " (pass --wait to wait for it)") from None
                    if not told and on_wait is not None:
                        on_wait(msg + "; waiting")
                        told = True
                    time.sleep(poll)
        except BaseException:
            os.close(fd)
            raise
        info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": now()}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, info, 0)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.ftruncate(self.fd, 0)
            except OSError:
                pass
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def display(p: Path) -> str:
    try:
        rel = os.path.relpath(Path(p).resolve(), Path.cwd().resolve())
    except ValueError:
        return str(p)
    return str(p) if rel.startswith("..") else rel
