"""scripts/gpu_take_in.sh: a GPU call's files are checked whole before anything is taken in."""
from __future__ import annotations

import hashlib
import io
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "gpu_take_in.sh"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _tgz(path: Path, files: dict[str, bytes]) -> None:
    with tarfile.open(path, "w:gz") as t:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))


def _call(tmp: Path, n_parts: int = 3):
    """A fake call's files: a store with one run, logs with the parts' sums, a checkpoint tar in parts."""
    src = tmp / "call"
    src.mkdir()
    _tgz(src / "store.tar.gz", {"runs/abc/status.json": b'{"status": "partial"}'})
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as t:
        data = bytes(range(256)) * 400
        info = tarfile.TarInfo("runs/abc/checkpoints/ckpt-000000000120.bin")
        info.size = len(data)
        t.addfile(info, io.BytesIO(data))
    raw = buf.getvalue()
    step = -(-len(raw) // n_parts)
    parts = {f"ckpt.part.{i:02d}": raw[i * step:(i + 1) * step] for i in range(n_parts)}
    sums = "".join(f"{hashlib.sha256(b).hexdigest()}  {n}\n" for n, b in parts.items())
    _tgz(src / "logs.tar.gz", {"./ckpt.sha256": sums.encode(), "./wall.txt": b"stage formal wall: 570 s\n"})
    return src, parts


def _run(cwd: Path, *args: str, env: dict | None = None):
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True,
                          env={"PATH": "/usr/bin:/bin", **(env or {})}, timeout=60)


def test_takes_in_a_whole_call(tmp_path):
    src, parts = _call(tmp_path)
    rest = tmp_path / "rest"
    rest.mkdir()
    for i, (name, b) in enumerate(parts.items()):
        (src if i < 2 else rest).joinpath(name).write_bytes(b)
    work = tmp_path / "repo"
    work.mkdir()
    r = _run(work, str(src), str(tmp_path / "local"), "c1")
    assert r.returncode == 2 and "2 of the call's 3 checkpoint parts" in r.stderr
    assert not (work / "gpu_ckpt").exists() and not (tmp_path / "local").exists()  # nothing half-done
    r = _run(work, str(src), str(tmp_path / "local"), "c1", env={"REST": str(rest)})
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "local" / "runs" / "abc" / "status.json").is_file()
    assert sorted(p.name for p in (work / "gpu_ckpt").iterdir()) == sorted(parts)
    assert "gpu_ckpt_vault.sh keep c1" in r.stdout  # gpu_ckpt/ alone does not outlast the checkout
    assert (work / "gpu_calls" / "c1" / "wall.txt").is_file()
    with tarfile.open(work / "gpu_store" / "store.tar.gz") as t:
        assert "runs/abc/status.json" in t.getnames()


def test_refuses_a_part_that_is_not_the_calls(tmp_path):
    src, parts = _call(tmp_path)
    for name, b in parts.items():
        (src / name).write_bytes(b)
    (src / "ckpt.part.01").write_bytes(parts["ckpt.part.01"][:-1] + b"\0")
    work = tmp_path / "repo"
    work.mkdir()
    r = _run(work, str(src), str(tmp_path / "local"))
    assert r.returncode == 2 and "ckpt.part.01" in r.stderr and "sha256" in r.stderr
    assert not (work / "gpu_ckpt").exists()


def test_refuses_a_torn_archive(tmp_path):
    src, parts = _call(tmp_path)
    for name, b in parts.items():
        (src / name).write_bytes(b)
    (src / "store.tar.gz").write_bytes((src / "store.tar.gz").read_bytes()[:20])
    work = tmp_path / "repo"
    work.mkdir()
    r = _run(work, str(src), str(tmp_path / "local"))
    assert r.returncode == 2 and "store.tar.gz" in r.stderr


def test_a_call_without_checkpoints_and_the_kept_store(tmp_path):
    # a call made without CKPT=1: store, policies and loose log files, no parts
    src = tmp_path / "call"
    src.mkdir()
    _tgz(src / "store.tar.gz", {"runs/abc/status.json": b'{"status": "done"}'})
    _tgz(src / "policies.tar.gz", {"runs/abc/artifacts/policy.msgpack": b"p" * 64})
    (src / "gpu.txt").write_text("NVIDIA H200, 143771 MiB\n")
    (src / "wall.txt").write_text("stage validation_live wall: 301 s (limit 545 s)\n")
    local = tmp_path / "local"
    (local / "runs" / "data1" / "artifacts").mkdir(parents=True)
    (local / "runs" / "data1" / "artifacts" / "dataset.npz").write_bytes(b"d" * 64)
    (local / "runs" / "data1" / "status.json").write_text('{"status": "done"}')
    (local / "runs" / ".quarantine" / "data1.20261220T142119").mkdir(parents=True)  # a set-aside copy
    (local / "runs" / ".quarantine" / "data1.20261220T142119" / "status.json").write_text('{"status": "done"}')
    work = tmp_path / "repo"
    (work / "reports").mkdir(parents=True)
    r = _run(work, str(src), str(local), "c7", env={"KEEP": "reports/store.tar.gz"})
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (work / "gpu_calls" / "c7").iterdir()) == ["gpu.txt", "wall.txt"]
    assert not list((work / "gpu_ckpt").iterdir())
    with tarfile.open(work / "gpu_store" / "store.tar.gz") as t:  # what the next call carries
        carried = set(t.getnames())
    assert "runs/abc/status.json" in carried
    assert not [n for n in carried if ".quarantine" in n or n.endswith("dataset.npz")]
    # the dataset goes in a carry call of its own (gpu_data/KEY.dataset.npz; gpu_call.sh checks its sha256)
    assert (work / "gpu_data" / "data1.dataset.npz").read_bytes() == b"d" * 64
    with tarfile.open(work / "reports" / "store.tar.gz") as t:  # what is committed: no dataset, no policy
        names = set(t.getnames())
    assert {"runs/abc/status.json", "runs/data1/status.json"} <= names
    assert not [n for n in names if n.endswith(("dataset.npz", "policy.msgpack")) or ".quarantine" in n]
    # a KEEP that cannot be written is an error, not a silent skip (a folder not there yet is made)
    (work / "blocked").write_text("a file, not a folder")
    r = _run(work, str(src), str(local), "c8", env={"KEEP": "blocked/store.tar.gz"})
    assert r.returncode == 2 and "KEEP=blocked/store.tar.gz" in r.stderr
    assert not (work / "gpu_calls" / "c8").exists()  # refused before anything was taken in
    r = _run(work, str(src), str(local), "c9", env={"KEEP": "reports/new/store.tar.gz"})
    assert r.returncode == 0 and (work / "reports" / "new" / "store.tar.gz").is_file(), r.stderr


def test_the_kept_store_counts_a_run_without_its_policy_as_done(tmp_path):
    """The committed store leaves trained policies out; each such run gets pruned.json, so a new
    checkout's store (and the report built from it) still counts the run done, while a policy gone
    missing without that record, or with another sha256, is still a corrupt run."""
    from sdo.orchestrate.store import RunDir

    local = tmp_path / "local"
    run = RunDir(local / "runs", "run1")
    run.path.mkdir(parents=True)
    run.write_artifact("policy.msgpack", b"policy bytes" * 50)
    run.write_results({"eval_return": 46.06})
    run.set_status("done")
    assert run.state() == "done"
    src = tmp_path / "call"
    src.mkdir()
    _tgz(src / "store.tar.gz", {"runs/abc/status.json": b'{"status": "partial"}'})
    work = tmp_path / "repo"
    (work / "reports").mkdir(parents=True)
    r = _run(work, str(src), str(local), "c10", env={"KEEP": "reports/store.tar.gz"})
    assert r.returncode == 0, r.stderr
    assert run.state() == "done" and not (run.path / "pruned.json").exists()  # the local store is untouched
    for archive in (work / "reports" / "store.tar.gz", work / "gpu_store" / "store.tar.gz"):
        new = tmp_path / archive.parent.name
        with tarfile.open(archive) as t:
            assert "runs/run1/artifacts/policy.msgpack" not in t.getnames()
            t.extractall(new, filter="data")
        copy = RunDir(new / "runs", "run1")
        assert copy.state() == "done", copy.problems()
        assert copy.results() == {"eval_return": 46.06}
    (copy.path / "pruned.json").write_text('{"policy.msgpack": "' + "0" * 64 + '"}')
    assert copy.state() == "corrupt" and "artifact missing" in copy.problems()[0]
    (copy.path / "pruned.json").unlink()
    assert copy.state() == "corrupt"


def test_policies_that_came_back_in_parts_are_joined_and_checked(tmp_path):
    """Two groups' policies (~25 MB) do not come back as one file (16 MiB at most), so gpu_call.sh
    splits them into policies.part.NN with policies.sha256; a torn or missing part is refused before
    anything is taken in."""
    src = tmp_path / "call"
    src.mkdir()
    _tgz(src / "store.tar.gz", {"runs/abc/status.json": b'{"status": "done"}'})
    _tgz(tmp_path / "policies.tar.gz", {"runs/abc/artifacts/policy.msgpack": bytes(range(256)) * 300})
    whole = (tmp_path / "policies.tar.gz").read_bytes()
    half = len(whole) // 2
    (src / "policies.part.00").write_bytes(whole[:half])
    (src / "policies.part.01").write_bytes(whole[half:-1])  # torn: its last byte missing
    (src / "policies.sha256").write_text(f"{hashlib.sha256(whole).hexdigest()}  policies.tar.gz\n")
    work = tmp_path / "repo"
    work.mkdir()
    local = tmp_path / "local"
    r = _run(work, str(src), str(local), "c11")
    assert r.returncode == 2 and "policies.part" in r.stderr and "sha256" in r.stderr, r.stderr
    assert not local.exists() and not (work / "gpu_policies").exists()
    (src / "policies.part.01").write_bytes(whole[half:])
    r = _run(work, str(src), str(local), "c11")
    assert r.returncode == 0, r.stderr
    assert (local / "runs/abc/artifacts/policy.msgpack").read_bytes() == bytes(range(256)) * 300
    assert (work / "gpu_policies" / "c11.tar.gz").read_bytes() == whole
    (src / "policies.sha256").unlink()
    r = _run(work, str(src), str(local), "c12")
    assert r.returncode == 2 and "no policies.sha256" in r.stderr


def test_a_warm_machines_store_is_not_overwritten_by_the_carried_one(tmp_path):
    """On a warm machine the store left by the last call is newer than the carried one: restoring the
    carried store only adds what is missing (2026-12-21: it put an earlier day's partial status back
    over a finished run)."""
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    (repo / "experiments").mkdir()
    shutil.copy(SCRIPT.parent / "gpu_call.sh", repo / "scripts" / "gpu_call.sh")
    shutil.copy(SCRIPT.parent / "ckpt_lib.sh", repo / "scripts" / "ckpt_lib.sh")
    (repo / "experiments" / "x.yaml").write_text("study: x\nstages: []\n")
    (repo / "gpu_store").mkdir()
    _tgz(repo / "gpu_store" / "store.tar.gz", {"runs/old/status.json": b'{"status": "partial"}',
                                                 "runs/old/metrics.jsonl": b'{"step": 1}\n',
                                                 "runs/new/status.json": b'{"status": "done"}'})
    store = tmp_path / "machine" / "store"
    (store / "runs" / "old").mkdir(parents=True)
    (store / "runs" / "old" / "status.json").write_text('{"status": "done"}')
    (store / "runs" / "old" / "metrics.jsonl").write_text('{"step": 1}\n{"step": 2}\n')
    out = tmp_path / "out"
    out.mkdir()
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "OUT": str(out), "SKIP_INSTALL": "1", "SPEC": "experiments/x.yaml",
           "GPU_STORE_DIR": str(store), "GPU_PARTS_DIR": str(tmp_path / "machine" / "parts"),
           "STAGE_DIR": str(tmp_path / "machine" / "stage")}
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "-"], cwd=repo, capture_output=True, text=True,
                       env=env, timeout=60)
    assert "restored the run store" in r.stdout and "kept the warm machine's store (1 run folder(s))" in r.stdout, \
        r.stdout + r.stderr
    assert (store / "runs" / "old" / "status.json").read_text() == '{"status": "done"}'
    assert (store / "runs" / "old" / "metrics.jsonl").read_text() == '{"step": 1}\n{"step": 2}\n'
    assert (store / "runs" / "new" / "status.json").read_text() == '{"status": "done"}'  # added
    # a fresh machine (empty store) gets the carried store whole
    fresh = tmp_path / "fresh" / "store"
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "-"], cwd=repo, capture_output=True, text=True,
                       env={**env, "GPU_STORE_DIR": str(fresh)}, timeout=60)
    assert "kept the warm" not in r.stdout, r.stdout
    assert (fresh / "runs" / "old" / "status.json").read_text() == '{"status": "partial"}'


def _fake_repo(tmp_path: Path, *, pruned_aware: bool) -> tuple[Path, dict]:
    """A checkout with gpu_call.sh, a spec and an sdo/ whose store knows pruned.json or not; no CLI
    (the stage itself fails at once), and the env of a CPU rehearsal of a GPU call."""
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    (repo / "experiments").mkdir()
    (repo / "sdo" / "orchestrate").mkdir(parents=True)
    (repo / "sdo" / "orchestrate" / "store.py").write_text("PRUNED_FILE = 'pruned.json'\n" if pruned_aware else "X = 1\n")
    shutil.copy(SCRIPT.parent / "gpu_call.sh", repo / "scripts" / "gpu_call.sh")
    shutil.copy(SCRIPT.parent / "ckpt_lib.sh", repo / "scripts" / "ckpt_lib.sh")
    (repo / "experiments" / "x.yaml").write_text("study: x\nstages: []\n")
    out = tmp_path / "out"
    out.mkdir()
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "OUT": str(out), "SKIP_INSTALL": "1",
           "SPEC": "experiments/x.yaml", "GPU_STORE_DIR": str(tmp_path / "machine" / "store"),
           "GPU_PARTS_DIR": str(tmp_path / "machine" / "parts"), "STAGE_DIR": str(tmp_path / "machine" / "stage")}
    return repo, env


def _done_run(stage: str) -> dict[str, bytes]:
    return {"runs/k1/status.json": b'{"status": "done"}',
            "runs/k1/config.json": ('{"stage": "%s"}' % stage).encode(),
            "runs/k1/artifacts.json": b'{"policy.msgpack": {"sha256": "00", "size": 1}}',
            "runs/k1/results.json": b"{}"}


def test_a_stage_whose_finished_runs_lack_their_policies_is_refused_before_it_trains(tmp_path):
    """The study's pinned sdo/ predates pruned.json: a finished run without its policy would be set
    aside and trained again (2026-12-21: all 32 finished powered runs). gpu_call.sh refuses first."""
    repo, env = _fake_repo(tmp_path, pruned_aware=False)
    (repo / "gpu_store").mkdir()
    _tgz(repo / "gpu_store" / "store.tar.gz", _done_run("powered"))
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "powered"], cwd=repo, capture_output=True, text=True,
                       env=env, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "finished runs without their artifacts (powered: 1 run(s))" in r.stdout
    assert not (Path(env["OUT"]) / "stages.log").exists()  # nothing ran
    # another stage is not held up by it
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "formal_live"], cwd=repo, capture_output=True, text=True,
                       env=env, timeout=60)
    assert "finished runs without" not in r.stdout and (Path(env["OUT"]) / "stages.log").exists()
    # the policies carried: the stage may run
    (repo / "gpu_policies").mkdir()
    _tgz(repo / "gpu_policies" / "c.tar.gz", {"runs/k1/artifacts/policy.msgpack": b"p"})
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "powered"], cwd=repo, capture_output=True, text=True,
                       env=env, timeout=60)
    assert "finished runs without" not in r.stdout, r.stdout
    # an sdo/ that knows pruned.json is not checked
    repo2, env2 = _fake_repo(tmp_path / "b", pruned_aware=True)
    (repo2 / "gpu_store").mkdir()
    _tgz(repo2 / "gpu_store" / "store.tar.gz", _done_run("powered"))
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "powered"], cwd=repo2, capture_output=True, text=True,
                       env=env2, timeout=60)
    assert "finished runs without" not in r.stdout


def test_policies_a_killed_call_left_on_the_machine_come_back_with_the_next_call(tmp_path):
    """A call killed at the tool's limit packs nothing; what it trained is still on the warm machine and
    comes back with the next call (2026-12-21: 16 policies were lost so)."""
    repo, env = _fake_repo(tmp_path, pruned_aware=True)
    store = Path(env["GPU_STORE_DIR"])
    (store / "runs" / "k1" / "artifacts").mkdir(parents=True)
    (store / ".machine_since").touch()  # the machine's first call
    os.utime(store / ".machine_since", (1_000_000_000, 1_000_000_000))
    (store / "runs" / "k1" / "artifacts" / "policy.msgpack").write_bytes(b"trained by the killed call")
    (store / "runs" / "k1" / "status.json").write_text('{"status": "done"}')
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "powered"], cwd=repo, capture_output=True, text=True,
                       env=env, timeout=60)
    with tarfile.open(Path(env["OUT"]) / "policies.tar.gz") as t:
        assert t.getnames() == ["runs/k1/artifacts/policy.msgpack"], r.stdout + r.stderr


def test_checkpoints_come_back_for_unfinished_runs_only(tmp_path):
    """CKPT=1 sends the newest checkpoint of each run this machine trained that is not finished: a
    finished run (e.g. an earlier stage of the day on the same machine) needs none to go on."""
    repo, env = _fake_repo(tmp_path, pruned_aware=True)
    store = Path(env["GPU_STORE_DIR"])
    (store).mkdir(parents=True)
    (store / ".machine_since").touch()
    os.utime(store / ".machine_since", (1_000_000_000, 1_000_000_000))
    for key, status in (("fin", "done"), ("half", "partial")):
        ck = store / "runs" / key / "checkpoints"
        ck.mkdir(parents=True)
        for step in (10, 20):
            (ck / f"ckpt-{step:012d}.bin").write_bytes(b"c" * 100)
        (store / "runs" / key / "status.json").write_text('{"status": "%s"}' % status)
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "formal_live"], cwd=repo, capture_output=True, text=True,
                       env={**env, "CKPT": "1"}, timeout=60)
    with tarfile.open(Path(env["OUT"]) / "logs.tar.gz") as t:
        listed = t.extractfile("./ckpt.list").read().decode().split()
    assert listed == ["runs/half/checkpoints/ckpt-000000000020.bin"], r.stdout + r.stderr


def test_a_stop_request_left_by_a_killed_stage_is_not_kept(tmp_path):
    # a stage killed at its grace leaves runs/.stop (the driver's stop request) in the call's store
    # (2026-12-24, call 26): it is process state, so neither the local, the carried nor the kept store has it
    src = tmp_path / "call"
    src.mkdir()
    _tgz(src / "store.tar.gz", {"runs/abc/status.json": b'{"status": "running"}', "runs/.stop": b"4556"})
    local = tmp_path / "local"
    (local / "runs").mkdir(parents=True)
    work = tmp_path / "repo"
    (work / "reports").mkdir(parents=True)
    r = _run(work, str(src), str(local), "c26", env={"KEEP": "reports/store.tar.gz"})
    assert r.returncode == 0, r.stderr
    assert (local / "runs" / "abc" / "status.json").is_file() and not (local / "runs" / ".stop").exists()
    for f in (work / "gpu_store" / "store.tar.gz", work / "reports" / "store.tar.gz"):
        with tarfile.open(f) as t:
            names = set(t.getnames())
        assert "runs/abc/status.json" in names and "runs/.stop" not in names, f


def test_the_dataset_carried_in_its_own_call_is_put_back_only_where_its_sha256_is_the_runs(tmp_path):
    """gpu_store leaves the dataset run's dataset.npz out (13 MB; with it the store no longer fitted a
    call beside the tree, 2026-12-24): its own carry call puts it in /root/stage as KEY.dataset.npz,
    and gpu_call.sh copies it into the run only where its sha256 is the one artifacts.json records."""
    import hashlib
    repo, env = _fake_repo(tmp_path, pruned_aware=True)
    good, other = b"the dataset" * 100, b"another dataset" * 100
    sha = hashlib.sha256(good).hexdigest()
    art = ('{"dataset.npz": {"sha256": "%s", "size": %d}}' % (sha, len(good))).encode()
    (repo / "gpu_store").mkdir()
    _tgz(repo / "gpu_store" / "store.tar.gz", {"runs/d1/status.json": b'{"status": "done"}',
                                                 "runs/d1/artifacts.json": art,
                                                 "runs/d2/status.json": b'{"status": "done"}',
                                                 "runs/d2/artifacts.json": art})
    stage = Path(env["STAGE_DIR"])
    stage.mkdir(parents=True)
    (stage / "d1.dataset.npz").write_bytes(good)
    (stage / "d2.dataset.npz").write_bytes(other)  # not the file d2's artifacts.json names
    r = subprocess.run(["bash", "scripts/gpu_call.sh", "-"], cwd=repo, capture_output=True, text=True,
                       env=env, timeout=60)
    store = Path(env["GPU_STORE_DIR"])
    assert (store / "runs" / "d1" / "artifacts" / "dataset.npz").read_bytes() == good, r.stdout + r.stderr
    assert not (store / "runs" / "d2" / "artifacts" / "dataset.npz").exists()
    assert "runs/d2/: its dataset.npz is not data/dataset.npz" in r.stdout.replace("//", "/"), r.stdout
