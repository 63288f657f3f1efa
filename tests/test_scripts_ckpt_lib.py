"""scripts/ckpt_lib.sh and scripts/gpu_ckpt_rest.sh: checkpoint parts travel xz-compressed (with or
without the xz program), plain parts made before still read, and the rest call sends exactly the parts
the call did not."""
from __future__ import annotations

import io
import lzma
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LIB = ROOT / "scripts" / "ckpt_lib.sh"
REST = ROOT / "scripts" / "gpu_ckpt_rest.sh"


def _tar(tmp: Path) -> bytes:
    """A tar of two run checkpoints of float32 noise, like the real ones (incompressible mantissas)."""
    buf = io.BytesIO()
    rng = np.random.default_rng(0)
    with tarfile.open(fileobj=buf, mode="w") as t:
        for k in ("aaaa", "bbbb"):
            data = rng.standard_normal(300_000).astype(np.float32).tobytes()
            info = tarfile.TarInfo(f"runs/{k}/checkpoints/ckpt-000000000010.bin")
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _no_xz_path(tmp: Path) -> str:
    """A PATH holding what the library needs except xz (the GPU machine's image need not have it)."""
    d = tmp / "bin"
    if d.is_dir():
        return str(d)
    d.mkdir(parents=True)
    for tool in ("cat", "head", "od", "tr", "split", "python3", "bash"):
        src = shutil.which(tool)
        assert src, tool
        os.symlink(src, d / tool)
    return str(d)


def _lib(cmd: str, tmp: Path, stdin: bytes | None = None, path: str | None = None) -> bytes:
    env = {"PATH": path or os.environ["PATH"]}
    r = subprocess.run(["bash", "-c", f". {LIB} && {cmd}"], cwd=tmp, input=stdin, capture_output=True, env=env)
    assert r.returncode == 0, r.stderr.decode()
    return r.stdout


def test_compressed_parts_read_back_as_the_tar_with_and_without_xz(tmp_path):
    raw = _tar(tmp_path)
    for label, path in (("xz", None), ("python", _no_xz_path(tmp_path))):
        if label == "xz" and not shutil.which("xz"):
            continue
        d = tmp_path / label
        d.mkdir()
        packed = _lib("ckpt_compress", d, raw, path)
        assert packed[:6] == b"\xfd7zXZ\x00" and lzma.decompress(packed) == raw
        (d / "whole").write_bytes(packed)
        _lib("split -b 100000 -d -a 2 whole ckpt.part.", d, None, path)
        parts = sorted(p.name for p in d.glob("ckpt.part.*"))
        assert len(parts) >= 2
        assert _lib("ckpt_stream " + " ".join(parts), d, None, path) == raw
    if shutil.which("xz"):  # each tool reads what the other wrote
        for writer, reader in (("xz", "python"), ("python", "xz")):
            d = tmp_path / writer
            parts = " ".join(sorted(p.name for p in d.glob("ckpt.part.*")))
            assert _lib("ckpt_stream " + parts, d, None, _no_xz_path(tmp_path / "r") if reader == "python" else None) == raw


def test_plain_parts_from_before_compression_still_read(tmp_path):
    raw = _tar(tmp_path)
    (tmp_path / "whole").write_bytes(raw)
    _lib("split -b 500000 -d -a 2 whole ckpt.part.", tmp_path)
    parts = sorted(p.name for p in tmp_path.glob("ckpt.part.*"))
    assert _lib("ckpt_stream " + " ".join(parts), tmp_path) == raw
    r = subprocess.run(["bash", "-c", f". {LIB} && ckpt_stream"], capture_output=True)
    assert r.returncode != 0  # no parts named: a failure, not an empty archive


def _rest(parts_dir: Path, out: Path) -> subprocess.CompletedProcess:
    out.mkdir()
    return subprocess.run(["bash", str(REST)], capture_output=True, text=True,
                          env={**os.environ, "GPU_PARTS_DIR": str(parts_dir), "OUT": str(out)})


def test_the_rest_call_sends_the_parts_the_call_did_not(tmp_path):
    parts = tmp_path / "parts"
    parts.mkdir()
    for i in range(5):
        (parts / f"ckpt.part.{i:02d}").write_bytes(bytes([i]) * 10)
    (parts / "sent").write_text("ckpt.part.00\nckpt.part.01\n")
    r = _rest(parts, tmp_path / "o1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in (tmp_path / "o1").glob("ckpt.part.*")) == ["ckpt.part.02", "ckpt.part.03", "ckpt.part.04"]
    assert len((tmp_path / "o1" / "ckpt_rest.sha256").read_text().splitlines()) == 5

    (parts / "sent").write_text("".join(f"ckpt.part.{i:02d}\n" for i in range(5)))
    r = _rest(parts, tmp_path / "o2")
    assert r.returncode == 0 and "nothing to send" in r.stdout
    assert not list((tmp_path / "o2").glob("ckpt.part.*"))

    (parts / "sent").unlink()  # parts made before the list existed: the call sent the first three
    r = _rest(parts, tmp_path / "o3")
    assert r.returncode == 0
    assert sorted(p.name for p in (tmp_path / "o3").glob("ckpt.part.*")) == ["ckpt.part.03", "ckpt.part.04"]

    shutil.rmtree(parts)
    r = _rest(parts, tmp_path / "o4")
    assert r.returncode == 3 and "no checkpoint parts" in r.stdout
