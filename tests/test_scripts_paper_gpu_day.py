"""scripts/paper_gpu_day.sh: a fresh checkout's committed study store, rebuilt by the study's pinned
code, is the store the GPU calls carry (the dataset run bit-identical, under the committed run keys)."""
from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMIT = "d3be9ec"  # the study's pinned code (experiments/paper_gpu_plan.md)
pytestmark = pytest.mark.skipif(shutil.which("bash") is None or shutil.which("git") is None,
                                reason="needs bash and git")


def _pinned_code(dest: Path, extra: dict[str, bytes] | None = None) -> None:
    """gpu_code/sdo-<commit>....tar.gz as scripts/study_code.sh makes it (``extra``: files added to sdo/)."""
    raw = subprocess.run(["git", "-C", str(ROOT), "archive", COMMIT, "sdo"], capture_output=True, check=True).stdout
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(raw)) as src, tarfile.open(dest / f"sdo-{COMMIT}ccccc.tar.gz", "w:gz") as out:
        for m in src.getmembers():
            out.addfile(m, src.extractfile(m) if m.isfile() else None)
        for name, data in (extra or {}).items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            out.addfile(info, io.BytesIO(data))


def _checkout(tmp: Path) -> Path:
    repo = tmp / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "paper_gpu_day.sh", repo / "scripts")
    shutil.copytree(ROOT / "experiments", repo / "experiments")
    (repo / "data").mkdir()
    (repo / "data" / "dataset.npz").symlink_to(ROOT / "data" / "dataset.npz")  # the data stage's from_file
    (repo / "reports" / "paper_gpu").mkdir(parents=True)
    shutil.copy(ROOT / "reports" / "paper_gpu" / "store.tar.gz", repo / "reports" / "paper_gpu")
    return repo


def _run(repo: Path, parent: Path):
    env = {**os.environ, "PREP_DEVICE": "0", "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    return subprocess.run(["bash", str(repo / "scripts" / "paper_gpu_day.sh"), str(parent)], cwd=repo, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def has_commit():
    r = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{COMMIT}^{{commit}}"], capture_output=True)
    if r.returncode != 0:
        pytest.fail(f"commit {COMMIT} (the study's pinned code) is not in this clone's history")


def test_the_committed_store_rebuilds_under_its_keys(tmp_path, has_commit):
    repo = _checkout(tmp_path)
    _pinned_code(repo / "gpu_code")
    parent = tmp_path / "paper"
    r = _run(repo, parent)
    assert r.returncode == 0, r.stderr
    with tarfile.open(repo / "gpu_store" / "store.tar.gz") as t:
        names = t.getnames()
    committed = tarfile.open(repo / "reports" / "paper_gpu" / "store.tar.gz").getnames()
    runs = {n.split("/")[1] for n in committed if n.count("/") >= 1 and n.split("/")[1] and n.split("/")[1] != ".lock"}
    # the carried store holds the committed runs (no new key), the rebuilt dataset, no set-aside copy
    assert runs and runs == {n.split("/")[1] for n in names if n.count("/") >= 1 and n.split("/")[1] not in ("", ".lock")}
    assert [n for n in names if n.endswith("artifacts/dataset.npz")]
    assert not [n for n in names if ".quarantine" in n]
    # a second day on the same store parent is refused: its runs would be overwritten
    again = _run(repo, parent)
    assert again.returncode == 2 and "already holds runs" in again.stderr


def test_other_code_is_refused(tmp_path, has_commit):
    # code other than the pinned commit's (one more sdo/ file) has another code version: its data run
    # has another key, so the committed data run is not rebuilt and the script stops
    repo = _checkout(tmp_path)
    _pinned_code(repo / "gpu_code", {"sdo/_other.py": b"# not the study's code\n"})
    r = _run(repo, tmp_path / "paper")
    assert r.returncode == 2 and "was not rebuilt" in r.stderr, (r.returncode, r.stderr)
    assert not (repo / "gpu_store" / "store.tar.gz").exists()


def test_a_failed_dataset_run_says_why(tmp_path, has_commit):
    repo = _checkout(tmp_path)
    (repo / "data" / "dataset.npz").unlink()  # the data stage's from_file is missing
    _pinned_code(repo / "gpu_code")
    r = _run(repo, tmp_path / "paper")
    assert r.returncode == 2 and "data/dataset.npz" in r.stderr and "dataset run failed" in r.stderr, r.stderr
