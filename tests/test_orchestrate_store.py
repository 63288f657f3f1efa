"""Run store: atomic writes survive a crash mid-write, checkpoints, metric truncation, checksums."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sdo.orchestrate import RunStore, atomic_write_json
from sdo.orchestrate.store import Checkpoints


def test_crash_mid_write_keeps_old_file(tmp_path):
    p = tmp_path / "status.json"
    atomic_write_json(p, {"status": "done", "v": 1})
    # a real process killed (SIGKILL) in the middle of writing a large replacement
    code = (
        "import os,sys,signal; from sdo.orchestrate import store;\n"
        "orig = os.fsync\n"
        "def boom(fd): os.kill(os.getpid(), signal.SIGKILL)\n"
        "os.fsync = boom\n"
        f"store.atomic_write_json({str(p)!r}, {{'status': 'running', 'pad': 'x' * 10_000_000}})\n"
    )
    r = subprocess.run([sys.executable, "-c", code])
    assert r.returncode == -9
    assert json.loads(p.read_text()) == {"status": "done", "v": 1}
    leftovers = [f for f in os.listdir(tmp_path) if f != "status.json"]
    assert all(f.endswith(".tmp") for f in leftovers)  # only an orphan temp file, never a torn target


def test_exception_mid_write_cleans_up(tmp_path, monkeypatch):
    p = tmp_path / "a.json"
    atomic_write_json(p, [1])

    def bad(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", bad)
    with pytest.raises(OSError):
        atomic_write_json(p, [2])
    assert json.loads(p.read_text()) == [1] and os.listdir(tmp_path) == ["a.json"]


def test_checkpoints_pytree_bytes_keep_two(tmp_path):
    ck = Checkpoints(tmp_path / "ck")
    assert ck.latest() is None
    tree = {"params": {"w": np.arange(6.0).reshape(2, 3), "b": np.float32(1.5)}, "step": np.int64(3)}
    for s in (1, 2, 3):
        ck.save(s, tree)
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == ["ckpt-000000000002.npz", "ckpt-000000000003.npz"]
    step, got = ck.latest()
    assert step == 3 and np.array_equal(got["params"]["w"], tree["params"]["w"]) and got["params"]["b"] == 1.5
    ck.save(4, b"raw-bytes")
    assert ck.latest() == (4, b"raw-bytes")
    with pytest.raises(TypeError, match="pickle-free"):
        ck.save(5, {"x": object()})


def test_metrics_truncate_and_artifact_checksums(tmp_path):
    rd = RunStore(tmp_path).run("k1")
    rd.init({"kind": "x"})
    for s in range(1, 6):
        rd.append_metrics(s, {"loss": 1.0 / s})
    with open(rd.metrics_path, "a") as f:
        f.write('{"step": 6, "lo')  # torn line from a kill
    rd.truncate_metrics(3)
    assert [m["step"] for m in rd.read_metrics()] == [1, 2, 3]
    rd.truncate_metrics(None)
    assert rd.read_metrics() == []
    rd.write_artifact("a.bin", b"hello")
    assert rd.artifacts()["a.bin"]["sha256"] == "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
    assert rd.verify_artifacts() == []
    (rd.artifacts_dir / "a.bin").write_bytes(b"tampered")
    assert rd.verify_artifacts() == ["a.bin"]
    with pytest.raises(ValueError):
        rd.write_artifact("../x", b"")


def test_store_files_get_a_plain_open_s_mode(tmp_path):
    """Run-store files (status, config, metrics, artifacts, checkpoints) get what open() would give
    under the umask, like the report's files, not mkstemp's private 0600."""
    import os
    import stat

    rd = RunStore(tmp_path).run("k1")
    rd.init({"kind": "x"})
    rd.write_artifact("a.bin", b"hello")
    rd.append_metrics(1, {"loss": 1.0})
    rd.ckpt.save(1, b"state")
    umask = os.umask(0)
    os.umask(umask)
    files = [p for p in rd.path.rglob("*") if p.is_file()]
    assert len(files) >= 4
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f


def test_status_lifecycle(tmp_path):
    rd = RunStore(tmp_path).run("k2")
    rd.init({"kind": "x"})
    assert rd.state() == "todo"
    rd.set_status("running")
    assert rd.state() == "todo"  # killed before any checkpoint: starts over
    rd.ckpt.save(1, b"x")
    assert rd.state() == "partial"
    rd.set_status("running")
    assert rd.status()["attempts"] == 2
    rd.set_status("done")
    assert rd.state() == "todo"  # done without results.json is not done
    rd.write_results({"a": 1})
    assert rd.state() == "done"
