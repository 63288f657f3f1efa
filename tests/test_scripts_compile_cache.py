"""scripts/gpu_compile_cache.sh: a machine's Warp and JAX caches packed, carried and unpacked intact.

The caches are stand-in files (generated); the script's own paths are pointed at temporary folders.
"""
from __future__ import annotations

import io
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest
from git_fixtures import GIT_ENV, commit_all
from git_fixtures import git as _git

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_compile_cache.sh"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _run(cmd: str, tmp: Path, **extra) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp / "home"), "WARP_CACHE_DIR": str(tmp / "home/.cache/warp"),
           "JAX_COMPILATION_CACHE_DIR": str(tmp / "jaxcache"), "OUT": str(tmp / "out"),
           "CACHE_SRC": str(tmp / "repo/gpu_cache"), **extra}
    return subprocess.run(["bash", str(SCRIPT), cmd], cwd=tmp, env=env, capture_output=True, text=True,
                          timeout=60)


def _caches(tmp: Path) -> dict[str, bytes]:
    files = {"home/.cache/warp/1.18.0/wp_smooth_9b1e724/wp_smooth_9b1e724.sm90.cubin": b"\x7fELF" + bytes(range(256)) * 40,
             "home/.cache/warp/1.18.0/wp_smooth_9b1e724/wp_smooth_9b1e724.meta": b'{"shared_memory_bytes": {}}',
             "jaxcache/jit_train-5f0c0e-cache": b"xla executable " * 500}
    for rel, body in files.items():
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_bytes(body)
    (tmp / "out").mkdir()
    return files


def _carry(tmp: Path) -> Path:
    """What the next day's first call carries: the two returned files in gpu_cache/."""
    src = tmp / "repo" / "gpu_cache"
    src.mkdir(parents=True)
    for name in ("compile_cache.tar.gz", "compile_cache.sha256"):
        shutil.copy(tmp / "out" / name, src / name)
    return src


def test_pack_then_unpack_on_a_fresh_machine_restores_every_file(tmp_path):
    files = _caches(tmp_path)
    r = _run("pack", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "3 files" in r.stdout
    _carry(tmp_path)
    shutil.rmtree(tmp_path / "home")  # a fresh machine: no caches
    shutil.rmtree(tmp_path / "jaxcache")
    r = _run("unpack", tmp_path)
    assert r.returncode == 0, r.stderr
    for rel, body in files.items():
        assert (tmp_path / rel).read_bytes() == body, rel


def test_unpack_never_overwrites_what_the_machine_has(tmp_path):
    _caches(tmp_path)
    assert _run("pack", tmp_path).returncode == 0
    _carry(tmp_path)
    newer = tmp_path / "jaxcache/jit_train-5f0c0e-cache"
    newer.write_bytes(b"compiled on this machine")
    assert _run("unpack", tmp_path).returncode == 0
    assert newer.read_bytes() == b"compiled on this machine"


def test_unpack_refuses_a_changed_archive_and_extracts_nothing(tmp_path):
    _caches(tmp_path)
    assert _run("pack", tmp_path).returncode == 0
    src = _carry(tmp_path)
    shutil.rmtree(tmp_path / "home")
    blob = bytearray((src / "compile_cache.tar.gz").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (src / "compile_cache.tar.gz").write_bytes(bytes(blob))
    r = _run("unpack", tmp_path)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "sha256" in r.stderr and "compile_cache.tar.gz" in r.stderr
    assert not (tmp_path / "home").exists()


def test_unpack_refuses_an_archive_with_paths_outside_the_caches(tmp_path):
    _caches(tmp_path)
    src = tmp_path / "repo" / "gpu_cache"
    src.mkdir(parents=True)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        info = tarfile.TarInfo(str(tmp_path / "repo" / "sdo" / "x.py").lstrip("/"))
        info.size = 3
        tar.addfile(info, io.BytesIO(b"bad"))
    (src / "compile_cache.tar.gz").write_bytes(buf.getvalue())
    subprocess.run("sha256sum compile_cache.tar.gz > compile_cache.sha256", shell=True, cwd=src, check=True)
    r = _run("unpack", tmp_path)
    assert r.returncode == 2
    assert "outside" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "repo" / "sdo").exists()


def test_pack_refuses_a_cache_over_one_returned_file_and_leaves_nothing(tmp_path):
    _caches(tmp_path)
    r = _run("pack", tmp_path, CACHE_MAX_BYTES="100")
    assert r.returncode == 2
    assert "over one returned file" in r.stderr and r.stderr.count("\n") == 1
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize("cmd, msg", [("pack", "no compile cache here"), ("unpack", "not carried"),
                                      ("bogus", "usage")])
def test_refusals_are_one_line_exit_2(tmp_path, cmd, msg):
    (tmp_path / "out").mkdir()
    r = _run(cmd, tmp_path)
    assert r.returncode == 2
    assert msg in r.stderr and r.stderr.count("\n") == 1


# keep / restore: the cache kept in a repository's history, restored in a clone

def _in_repo(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=repo, env=GIT_ENV, capture_output=True,
                          text=True, timeout=60)


def _repo_with_pack(tmp: Path) -> Path:
    """A checkout whose gpu_cache/ holds what `pack` returned on a (stand-in) machine."""
    _caches(tmp)
    assert _run("pack", tmp).returncode == 0
    repo = tmp / "repo"
    (repo / "reports").mkdir(parents=True)
    (repo / "reports" / "README.md").write_text("results\n")
    (repo / ".gitignore").write_text("/gpu_cache/\n")
    commit_all(repo)
    _carry(tmp)
    return repo


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_keep_then_restore_in_a_clone_gives_back_the_same_archive(tmp_path):
    repo = _repo_with_pack(tmp_path)
    packed = (repo / "gpu_cache" / "compile_cache.tar.gz").read_bytes()
    before = _git(repo, "rev-parse", "HEAD").strip()
    r = _in_repo(repo, "keep", "call17-20261222")
    assert r.returncode == 0, r.stderr
    commits = _git(repo, "rev-list", f"{before}..HEAD").split()
    assert len(commits) == 2
    # the archive is in the first commit only; HEAD's tree and the checkout never hold it
    assert _git(repo, "ls-tree", "--name-only", f"{commits[1]}:vault/cache").split() == ["compile_cache.tar.gz"]
    assert _git(repo, "ls-tree", "-r", "--name-only", "HEAD", "--", "vault") == ""
    assert _git(repo, "status", "--porcelain") == ""
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], env=GIT_ENV, check=True)
    r = _in_repo(clone, "restore")
    assert r.returncode == 0, r.stderr
    assert (clone / "gpu_cache" / "compile_cache.tar.gz").read_bytes() == packed
    subprocess.run(["sha256sum", "-c", "--quiet", "compile_cache.sha256"], cwd=clone / "gpu_cache", check=True)
    assert _git(clone, "status", "--porcelain") == ""  # gpu_cache/ is git-ignored
    # the same cache again, under another name or the same, is refused and nothing moves
    head = _git(repo, "rev-parse", "HEAD")
    for name in ("call17-20261222", "again"):
        r = _in_repo(repo, "keep", name)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "kept already" in r.stderr
    assert _git(repo, "rev-parse", "HEAD") == head


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_restore_refuses_a_blob_unlike_the_manifest_and_writes_nothing(tmp_path):
    repo = _repo_with_pack(tmp_path)
    assert _in_repo(repo, "keep", "c1").returncode == 0
    man = repo / "reports" / "paper_gpu" / "cache_vault.json"
    text = man.read_text()
    sha = text.split('"sha256": "')[1][:64]
    man.write_text(text.replace(sha, "0" * 64))
    shutil.rmtree(repo / "gpu_cache")
    r = _in_repo(repo, "restore")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "sha256" in r.stderr
    assert list((repo / "gpu_cache").iterdir()) == []


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_keep_refuses_a_changed_archive_and_makes_no_commit(tmp_path):
    repo = _repo_with_pack(tmp_path)
    f = repo / "gpu_cache" / "compile_cache.tar.gz"
    f.write_bytes(f.read_bytes()[:-10])
    head = _git(repo, "rev-parse", "HEAD")
    r = _in_repo(repo, "keep", "c1")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "sha256" in r.stderr
    assert _git(repo, "rev-parse", "HEAD") == head
    r = _in_repo(repo, "restore")
    assert r.returncode == 2 and "no compile cache was kept" in r.stderr
