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
