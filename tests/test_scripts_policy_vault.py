"""scripts/gpu_policy_vault.sh: a call's trained policies kept in the repository's history, restored
in a clone byte for byte and into a run store, each policy checked against its run's artifacts.json.

The policies are stand-in bytes (generated), in the layout scripts/gpu_call.sh returns them.
"""
from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest
from git_fixtures import GIT_ENV, commit_all
from git_fixtures import git as _git

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_policy_vault.sh"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None or shutil.which("git") is None,
                                reason="needs bash and git")
KEYS = ["478ed7814135a2be", "e4c6228946c3723f"]


def _run(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=repo, env=GIT_ENV, capture_output=True,
                          text=True, timeout=60)


def _policies(keys=KEYS, extra: str | None = None) -> tuple[bytes, dict[str, bytes]]:
    bodies = {k: hashlib.sha256(k.encode()).digest() * 500 for k in keys}
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for k, body in bodies.items():
            info = tarfile.TarInfo(f"runs/{k}/artifacts/policy.msgpack")
            info.size = len(body)
            tar.addfile(info, io.BytesIO(body))
        if extra:
            info = tarfile.TarInfo(extra)
            info.size = 3
            tar.addfile(info, io.BytesIO(b"bad"))
    return buf.getvalue(), bodies


def _store(root: Path, bodies: dict[str, bytes]) -> Path:
    """A run store's runs/ folder whose runs name each policy's sha256 (as the engine writes it)."""
    runs = root / "runs"
    for k, body in bodies.items():
        (runs / k).mkdir(parents=True)
        (runs / k / "artifacts.json").write_text(json.dumps(
            {"policy.msgpack": {"log": False, "sha256": hashlib.sha256(body).hexdigest(), "size": len(body)}}))
    return runs


def _repo(tmp: Path, archive: bytes) -> Path:
    repo = tmp / "repo"
    (repo / "reports").mkdir(parents=True)
    (repo / "reports" / "README.md").write_text("results\n")
    (repo / ".gitignore").write_text("/gpu_policies/\n")
    commit_all(repo)
    (repo / "gpu_policies").mkdir()
    (repo / "gpu_policies" / "call22-20261223.tar.gz").write_bytes(archive)
    return repo


def test_keep_then_restore_in_a_clone_into_a_store(tmp_path):
    archive, bodies = _policies()
    repo = _repo(tmp_path, archive)
    store = _store(tmp_path / "st", bodies)
    before = _git(repo, "rev-parse", "HEAD").strip()
    r = _run(repo, "keep", "call22-20261223", str(store))
    assert r.returncode == 0, r.stderr
    assert "kept: 2 policies of call22-20261223" in r.stdout
    commits = _git(repo, "rev-list", f"{before}..HEAD").split()
    assert len(commits) == 2
    # the archive is in the first commit only; HEAD's tree and the checkout never hold it
    assert _git(repo, "ls-tree", "--name-only", f"{commits[1]}:vault/policies").split() == ["call22-20261223.tar.gz"]
    assert _git(repo, "ls-tree", "-r", "--name-only", "HEAD", "--", "vault") == ""
    assert _git(repo, "status", "--porcelain") == ""
    man = json.loads((repo / "reports" / "paper_gpu" / "policy_vault.json").read_text())
    assert man["kept"][0]["runs"] == sorted(KEYS) and man["kept"][0]["bytes"] == len(archive)

    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], env=GIT_ENV, check=True)
    fresh = _store(tmp_path / "fresh", bodies)  # the committed store, restored elsewhere: no policies yet
    r = _run(clone, "restore", "call22-20261223", str(fresh))
    assert r.returncode == 0, r.stderr
    assert (clone / "gpu_policies" / "call22-20261223.tar.gz").read_bytes() == archive
    for k, body in bodies.items():
        assert (fresh / k / "artifacts" / "policy.msgpack").read_bytes() == body
    assert _git(clone, "status", "--porcelain") == ""
    # the same archive again, under its name or another, is refused and nothing moves
    head = _git(repo, "rev-parse", "HEAD")
    for name in ("call22-20261223", "again"):
        if name != "call22-20261223":
            shutil.copy(repo / "gpu_policies" / "call22-20261223.tar.gz", repo / "gpu_policies" / f"{name}.tar.gz")
        r = _run(repo, "keep", name)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "kept already" in r.stderr
    assert _git(repo, "rev-parse", "HEAD") == head


def test_keep_refuses_a_policy_unlike_its_run_and_makes_no_commit(tmp_path):
    archive, bodies = _policies()
    repo = _repo(tmp_path, archive)
    bodies[KEYS[1]] = b"another policy"
    store = _store(tmp_path / "st", bodies)
    head = _git(repo, "rev-parse", "HEAD")
    r = _run(repo, "keep", "call22-20261223", str(store))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert KEYS[1] in r.stderr and "artifacts.json" in r.stderr
    assert _git(repo, "rev-parse", "HEAD") == head and not (repo / "reports" / "paper_gpu").exists()


@pytest.mark.parametrize("extra, msg", [("runs/478ed7814135a2be/checkpoints/ckpt_000670.msgpack", "not a runs/<key>"),
                                        ("../sdo/x.py", "not a runs/<key>")])
def test_keep_refuses_an_archive_with_other_files(tmp_path, extra, msg):
    archive, _ = _policies(extra=extra)
    repo = _repo(tmp_path, archive)
    head = _git(repo, "rev-parse", "HEAD")
    r = _run(repo, "keep", "call22-20261223")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and msg in r.stderr
    assert _git(repo, "rev-parse", "HEAD") == head


def test_restore_refuses_a_blob_unlike_the_manifest_and_writes_nothing(tmp_path):
    archive, bodies = _policies()
    repo = _repo(tmp_path, archive)
    assert _run(repo, "keep", "call22-20261223").returncode == 0
    man = repo / "reports" / "paper_gpu" / "policy_vault.json"
    text = man.read_text()
    sha = text.split('"sha256": "')[1][:64]
    man.write_text(text.replace(sha, "0" * 64))
    shutil.rmtree(repo / "gpu_policies")
    store = _store(tmp_path / "st", bodies)
    r = _run(repo, "restore", "call22-20261223", str(store))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "sha256" in r.stderr
    assert list((repo / "gpu_policies").iterdir()) == []
    assert not any(store.rglob("policy.msgpack"))


@pytest.mark.parametrize("args, msg", [(("keep",), "usage"), (("keep", "a b"), "only letters"),
                                       (("keep", "nothere"), "no such file"),
                                       (("restore", "nothere"), "no policies were kept"),
                                       (("bogus", "x"), "usage")])
def test_refusals_are_one_line_exit_2(tmp_path, args, msg):
    archive, _ = _policies()
    repo = _repo(tmp_path, archive)
    r = _run(repo, *args)
    assert r.returncode == 2 and msg in r.stderr and r.stderr.count("\n") == 1, r.stderr
