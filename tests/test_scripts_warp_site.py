"""scripts/warp_site.sh: staged warp chunks are joined once each, in name order, wherever they lie."""
from __future__ import annotations

import io
import lzma
import subprocess
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _chunks(n: int) -> list[bytes]:
    """A tiny stand-in package ``warp`` packed as stage.sh packs warp-lang (tar | xz, split in n)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        body = b"__version__ = 'staged'\n" + b"# padding\n" * 4000
        info = tarfile.TarInfo("warp/__init__.py")
        info.size = len(body)
        tar.addfile(info, io.BytesIO(body))
    blob = lzma.compress(buf.getvalue(), preset=0)
    step = -(-len(blob) // n)
    parts = [blob[i * step:(i + 1) * step] for i in range(n)]
    assert all(parts) and b"".join(parts) == blob
    return parts


def _warp_site(cwd: Path, stage: Path, site: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = f". {ROOT / 'scripts' / 'warp_site.sh'} && warp_site"
    env = {"PATH": "/usr/bin:/bin", "WARP_STAGE": str(stage), "WARP_SITE": str(site), "OUT": str(out)}
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=60)


def test_duplicate_chunk_is_joined_once(tmp_path):
    parts = _chunks(3)
    stage, repo, site, out = (tmp_path / d for d in ("stage", "repo", "site", "out"))
    for d in (stage, repo / ".stage1", repo / ".stage2", out):
        d.mkdir(parents=True)
    # part.02 rode with an earlier call (copied to the stage folder, its .stage2 left behind), part.00
    # came with the second call, part.01 is carried by this one
    (stage / "part.02").write_bytes(parts[2])
    (repo / ".stage2" / "part.02").write_bytes(parts[2])
    (stage / "part.00").write_bytes(parts[0])
    (repo / ".stage1" / "part.01").write_bytes(parts[1])
    r = _warp_site(repo, stage, site, out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (site / "warp" / "__init__.py").read_text().startswith("__version__ = 'staged'")


def test_missing_chunk_is_reported(tmp_path):
    parts = _chunks(3)
    stage, repo, site, out = (tmp_path / d for d in ("stage", "repo", "site", "out"))
    for d in (stage, repo / ".stage2", out):
        d.mkdir(parents=True)
    (stage / "part.00").write_bytes(parts[0])
    (repo / ".stage2" / "part.02").write_bytes(parts[2])
    (stage / "part.02").write_bytes(parts[2])  # a duplicate must not count as the missing part.01
    r = _warp_site(repo, stage, site, out)
    assert r.returncode == 3
    assert "chunks gone (2 of 3)" in (out / "error.txt").read_text()
    assert not (site / "warp").exists()
