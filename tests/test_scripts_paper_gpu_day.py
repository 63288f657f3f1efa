"""scripts/paper_gpu_day.sh: a fresh checkout's committed study store, rebuilt by the study's pinned
code, is the store the GPU calls carry (the dataset run bit-identical, under the committed run keys)."""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from git_fixtures import GIT_ENV, commit_all

ROOT = Path(__file__).resolve().parents[1]
PINNED = ROOT / "reports" / "paper_gpu" / "sdo-d3be9ecc5cb4.tar.gz"  # the study's code (paper_gpu_plan.md)
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _pinned_code(dest: Path, extra: dict[str, bytes] | None = None) -> None:
    """gpu_code/: the committed pinned code, or a copy with ``extra`` files added to its sdo/."""
    dest.mkdir(parents=True, exist_ok=True)
    if not extra:
        shutil.copy(PINNED, dest / PINNED.name)
        return
    with tarfile.open(PINNED) as src, tarfile.open(dest / PINNED.name, "w:gz") as out:
        for m in src.getmembers():
            out.addfile(m, src.extractfile(m) if m.isfile() else None)
        for name, data in extra.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            out.addfile(info, io.BytesIO(data))


def _checkout(tmp: Path) -> Path:
    repo = tmp / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "paper_gpu_day.sh", repo / "scripts")
    shutil.copy(ROOT / "scripts" / "resume_policies.py", repo / "scripts")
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


def test_the_pinned_code_is_the_code_of_the_committed_runs(tmp_path):
    with tarfile.open(PINNED) as t:
        t.extractall(tmp_path, filter="data")
    got = subprocess.run([sys.executable, "-P", "-c", "from sdo.orchestrate.plan import code_version; print(code_version())"],
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(tmp_path)}, capture_output=True, text=True)
    assert got.returncode == 0, got.stderr
    with tarfile.open(ROOT / "reports" / "paper_gpu" / "store.tar.gz") as t:
        cvs = {json.load(t.extractfile(m)).get("code_version") for m in t.getmembers()
               if m.name.count("/") == 2 and m.name.endswith("/config.json")}
    assert cvs == {got.stdout.strip()}, (cvs, got.stdout)


def test_the_committed_store_rebuilds_under_its_keys(tmp_path):
    repo = _checkout(tmp_path)
    _pinned_code(repo / "gpu_code")
    parent = tmp_path / "paper"
    (repo / "gpu_pol_a").mkdir()  # a prepared day's policies: the rebuild (PREP_DEVICE=0) keeps them
    (repo / "gpu_pol_a" / "pol.tar.gz").write_bytes(b"policies")
    r = _run(repo, parent)
    assert r.returncode == 0, r.stderr
    assert (repo / "gpu_pol_a" / "pol.tar.gz").read_bytes() == b"policies"
    with tarfile.open(repo / "gpu_store" / "store.tar.gz") as t:
        names = t.getnames()
    committed = tarfile.open(repo / "reports" / "paper_gpu" / "store.tar.gz").getnames()
    runs = {n.split("/")[1] for n in committed if n.count("/") >= 1 and n.split("/")[1] and n.split("/")[1] != ".lock"}
    # the carried store holds the committed runs (no new key), no set-aside copy; the rebuilt dataset
    # travels on its own (gpu_data/KEY.dataset.npz), the file the store's dataset run records
    assert runs and runs == {n.split("/")[1] for n in names if n.count("/") >= 1 and n.split("/")[1] not in ("", ".lock")}
    assert not [n for n in names if ".quarantine" in n or n.endswith("dataset.npz")]
    (ds,) = list((repo / "gpu_data").glob("*.dataset.npz"))
    art = json.loads((parent / "runs" / ds.name.split(".")[0] / "artifacts.json").read_text())
    assert hashlib.sha256(ds.read_bytes()).hexdigest() == art["dataset.npz"]["sha256"]
    # a second day on the same store parent is refused: its runs would be overwritten
    again = _run(repo, parent)
    assert again.returncode == 2 and "already holds runs" in again.stderr


def test_other_code_is_refused(tmp_path):
    # code other than the pinned commit's (one more sdo/ file) has another code version: its data run
    # has another key, so the committed data run is not rebuilt and the script stops
    repo = _checkout(tmp_path)
    _pinned_code(repo / "gpu_code", {"sdo/_other.py": b"# not the study's code\n"})
    r = _run(repo, tmp_path / "paper")
    assert r.returncode == 2 and "was not rebuilt" in r.stderr, (r.returncode, r.stderr)
    assert not (repo / "gpu_store" / "store.tar.gz").exists()


def test_a_failed_dataset_run_says_why(tmp_path):
    repo = _checkout(tmp_path)
    (repo / "data" / "dataset.npz").unlink()  # the data stage's from_file is missing
    _pinned_code(repo / "gpu_code")
    r = _run(repo, tmp_path / "paper")
    assert r.returncode == 2 and "data/dataset.npz" in r.stderr and "dataset run failed" in r.stderr, r.stderr


WHEELS = ("mujoco-4.0.1-py3-none-any", "mujoco_core-4.0.1-cp312", "mujoco_mjx-3.17.0-py3-none-any",
          "pydantic-2.14.4-py3-none-any", "pydantic_core-2.50.5-cp312", "annotated_types-0.8.0-py3-none-any",
          "typing_inspection-0.4.5-py3-none-any", "pyyaml-6.0.5-cp312")


def _wheels(d: Path, leave_out: tuple[str, ...] = ()) -> None:
    d.mkdir()
    for w in WHEELS:
        if not w.startswith(leave_out):
            (d / f"{w}.whl").write_bytes(b"x")


def _staged(repo: Path) -> None:
    for i, size in enumerate((29360128, 29360128, 1000)):  # the day's 28 MiB chunks, sparse
        (repo / f".stage{i}").mkdir()
        with open(repo / f".stage{i}" / f"part.0{i}", "wb") as f:
            f.truncate(size)


def test_a_day_without_the_specs_wheels_is_refused(tmp_path):
    """The device's default wheel set lacks pydantic and pyyaml, which every gpu_call.sh call imports:
    the day is refused (naming them) when they are missing and cannot be fetched."""
    repo = _checkout(tmp_path)
    _pinned_code(repo / "gpu_code")
    (repo / ".gitignore").write_text(".whl/\n.stage*/\ngpu_store/\ngpu_code/\ngpu_data/\n")
    _wheels(repo / ".whl", leave_out=("pydantic", "pyyaml"))
    _staged(repo)
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "WHEELS_CMD": "false"}
    r = subprocess.run(["bash", str(repo / "scripts" / "paper_gpu_day.sh"), str(tmp_path / "p")], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "error: .whl: no wheel for pydantic-2 pydantic_core- pyyaml-" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


FAKE_STAGE = """#!/usr/bin/env bash
# stands in for ../shared/device/stage.sh warp: 83 MB of sparse parts of CHUNK_MB MiB, .stage0, .stage1, ...
left=83000000; c=$((CHUNK_MB * 1048576)); i=0
while [ $left -gt 0 ]; do
  s=$c; [ $left -lt $c ] && s=$left
  mkdir -p .stage$i && truncate -s $s .stage$i/part.$(printf %02d $i)
  left=$((left - s)); i=$((i + 1))
done
"""


def _carried_once(out: str, folders: list[str]) -> bool:
    """Each folder is in exactly one printed carry call, and that call comes before the stage's."""
    lines = out.splitlines()
    stage = next(i for i, ln in enumerate(lines) if '"gpu_store", "gpu_code"' in ln)
    for d in folders:
        calls = [i for i, ln in enumerate(lines) if "carry [" in ln and f'"{d}"' in ln]
        if len(calls) != 1 or calls[0] > stage:
            return False
    return True


def test_warp_is_staged_in_chunks_that_fit_beside_the_tree(tmp_path):
    """Each call carries the tree (tracked and untracked files git does not ignore) with its carry, at
    most 63 MiB here (the device refused 66.88 MB on 2026-12-21). The wheels go in two calls; warp-lang
    is staged in chunks as big as fit beside the tree; a tree that leaves too little is refused."""
    repo = _checkout(tmp_path)
    _pinned_code(repo / "gpu_code")
    (repo / ".gitignore").write_text(".whl/\n.whl_*/\n.stage*/\ngpu_store/\ngpu_code/\ngpu_data/\n")
    _wheels(repo / ".whl")
    _staged(repo)
    (tmp_path / "stage.sh").write_text(FAKE_STAGE)
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "STAGE_CMD": f"bash {tmp_path / 'stage.sh'}"}
    day = ["bash", str(repo / "scripts" / "paper_gpu_day.sh")]
    ok = subprocess.run([*day, str(tmp_path / "p1")], cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert sorted(p.name for p in (repo / ".whl_a").iterdir()) == sorted(p.name for p in (repo / ".whl").iterdir()
                                                                      if "mujoco_core" in p.name or "mujoco_studio" in p.name)
    assert list((repo / ".whl_a").iterdir()) and \
        len(list((repo / ".whl_a").iterdir())) + len(list((repo / ".whl_b").iterdir())) == len(WHEELS)
    assert _carried_once(ok.stdout, [".stage0", ".stage1", ".stage2"]) and ".stage3" not in ok.stdout  # kept
    with open(repo / "big.bin", "wb") as f:  # an untracked file that travels: 28 MiB chunks no longer fit
        f.truncate(20_000_000)
    r = subprocess.run([*day, str(tmp_path / "p2")], cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    sizes = [p.stat().st_size for p in sorted(repo.glob(".stage*/part.*"))]
    assert len(sizes) == 4 and sizes[0] < 28 * 1048576 and sum(sizes) == 83_000_000
    assert _carried_once(r.stdout, [".stage0", ".stage1", ".stage2", ".stage3"])
    assert '".stage3"' in next(ln for ln in r.stdout.splitlines() if ln.startswith("  1. carry"))  # the small one
    assert '6. carry ["gpu_data"]  mkdir -p /root/stage && cp gpu_data/*.dataset.npz /root/stage/' in r.stdout
    assert '7. carry ["gpu_store", "gpu_code"]' in r.stdout, r.stdout
    with open(repo / "big.bin", "wb") as f:
        f.truncate(60_000_000)
    r = subprocess.run([*day, str(tmp_path / "p3")], cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "leaves under 8 MiB a call for warp-lang's chunks" in r.stderr and "Traceback" not in r.stderr


def _day_checkout(tmp: Path, script: str, ignored: str) -> tuple[Path, dict[str, str]]:
    """A committed checkout ready for a day (pinned code, wheels, warp chunks, ``script`` beside
    paper_gpu_day.sh, ``ignored`` git-ignored) and the environment to run the day in."""
    repo = _checkout(tmp)
    shutil.copy(ROOT / "scripts" / script, repo / "scripts")
    shutil.copy(ROOT / "scripts" / "vault_lib.sh", repo / "scripts")
    shutil.copy(ROOT / "scripts" / "ckpt_lib.sh", repo / "scripts")
    _pinned_code(repo / "gpu_code")
    (repo / ".gitignore").write_text(f".whl/\n.whl_*/\n.stage*/\ngpu_store/\ngpu_code/\ngpu_data/\ngpu_pol_*/\n{ignored}\n")
    _wheels(repo / ".whl")
    _staged(repo)
    (tmp / "stage.sh").write_text(FAKE_STAGE)
    commit_all(repo)
    env = {**os.environ, **{k: v for k, v in GIT_ENV.items() if k.startswith("GIT_")},
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "STAGE_CMD": f"bash {tmp / 'stage.sh'}"}
    return repo, env


def test_a_kept_compile_cache_is_restored_and_gets_its_own_carry_call(tmp_path):
    """A compile cache kept in the history (gpu_compile_cache.sh keep) comes back to gpu_cache/ and the
    day prints its carry call (unpack) before the stage's; a cache whose blob is not the manifest's
    stops the day with one line."""
    repo, env = _day_checkout(tmp_path, "gpu_compile_cache.sh", "gpu_cache/")
    cache = repo / "gpu_cache"
    cache.mkdir()
    with tarfile.open(cache / "compile_cache.tar.gz", "w:gz") as t:
        info = tarfile.TarInfo("tmp/jaxcache/jit_train-cache")
        info.size = 4
        t.addfile(info, io.BytesIO(b"xla!"))
    subprocess.run("sha256sum compile_cache.tar.gz > compile_cache.sha256", shell=True, cwd=cache, check=True)
    kept = subprocess.run(["bash", "scripts/gpu_compile_cache.sh", "keep", "c1"], cwd=repo, env=GIT_ENV,
                          capture_output=True, text=True, timeout=60)
    assert kept.returncode == 0, kept.stderr
    packed = (cache / "compile_cache.tar.gz").read_bytes()
    shutil.rmtree(cache)
    day = ["bash", str(repo / "scripts" / "paper_gpu_day.sh")]
    ok = subprocess.run([*day, str(tmp_path / "p1")], cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert (cache / "compile_cache.tar.gz").read_bytes() == packed
    assert '5. carry ["gpu_cache"]  bash scripts/gpu_compile_cache.sh unpack' in ok.stdout, ok.stdout
    assert '7. carry ["gpu_store", "gpu_code"]' in ok.stdout
    assert _carried_once(ok.stdout, [".stage0", ".stage1", ".stage2", "gpu_cache", "gpu_data"])
    man = repo / "reports" / "paper_gpu" / "cache_vault.json"
    m = json.loads(man.read_text())
    m["kept"][-1]["sha256"] = "0" * 64
    man.write_text(json.dumps(m))
    r = subprocess.run([*day, str(tmp_path / "p2")], cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.strip().count("\n") == 0 and "sha256 is not the manifest's" in r.stderr, r.stderr


def test_a_resumed_day_lists_every_checkpoint_carry_and_the_stage_call_restores_them(tmp_path):
    """RESUME=1: the newest checkpoint set kept in the history comes back as one carry folder a part,
    the smallest folder rides with the first call's wheels, every other folder has its own call before
    the stage's, and the stage's call is made with CKPT=1 and followed by gpu_ckpt_rest.sh."""
    repo, env = _day_checkout(tmp_path, "gpu_ckpt_vault.sh", "/gpu_ckpt/\n/gpu_ckpt_*/")
    buf = io.BytesIO()  # two runs' checkpoints (generated bytes), as three parts: 12 MiB, 12 MiB, the rest
    with tarfile.open(fileobj=buf, mode="w") as t:
        for key in ("aaa", "bbb"):
            data = os.urandom(13 * 1048576)
            info = tarfile.TarInfo(f"runs/{key}/checkpoints/ckpt-000000000620.bin")
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    raw = buf.getvalue()
    (repo / "gpu_ckpt").mkdir()
    step = 12 * 1048576
    for i in range(3):
        (repo / "gpu_ckpt" / f"ckpt.part.{i:02d}").write_bytes(raw[i * step:(i + 1) * step])
    kept = subprocess.run(["bash", "scripts/gpu_ckpt_vault.sh", "keep", "call19"], cwd=repo, env=GIT_ENV,
                          capture_output=True, text=True, timeout=60)
    assert kept.returncode == 0, kept.stderr
    shutil.rmtree(repo / "gpu_ckpt")
    # the resumed stage named, one with no finished run in the committed store (`predictor_table1`, never
    # run; `formal` finished on 2026-12-25): no policy is carried (tests/test_resume_policies.py)
    ok = subprocess.run(["bash", str(repo / "scripts" / "paper_gpu_day.sh"), str(tmp_path / "p")], cwd=repo,
                        env={**env, "RESUME": "1", "RESUME_STAGES": "predictor_table1"}, capture_output=True, text=True,
                        timeout=600)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    folders = sorted(p.name for p in repo.glob("gpu_ckpt_*"))
    assert b"".join(p.read_bytes() for p in sorted(repo.glob("gpu_ckpt_*/ckpt.part.*"))) == raw
    lines = ok.stdout.splitlines()
    first = next(ln for ln in lines if ln.startswith("  1. carry"))
    smallest = min(folders, key=lambda d: sum(p.stat().st_size for p in (repo / d).iterdir()))
    assert f'"{smallest}"' in first and f"cp {smallest}/ckpt.part.* " in first, first
    assert _carried_once(ok.stdout, [*folders, ".stage0", ".stage1", ".stage2"]), ok.stdout
    assert "CKPT=1 SKIP_INSTALL=1" in ok.stdout and "gpu_ckpt_rest.sh" in ok.stdout
    assert "gpu_pol_" not in ok.stdout and "/root/stage/pol" not in ok.stdout
