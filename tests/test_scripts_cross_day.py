"""A 300M-step stage's path across working days, rehearsed on the CPU with the engine's test stages.

Day 1: `scripts/gpu_call.sh` (CKPT=1) is cut off by its deadline in the middle of a formal group; its
files are taken in (`gpu_take_in.sh`, KEEP= the committed store) and the checkpoint parts are kept in
the history (`gpu_ckpt_vault.sh keep`). Day 2: a fresh clone holds only what was committed; the
parts are restored, carried to a new "machine" the way the staging calls carry them, and the next
call resumes the runs from their checkpoints and finishes them with the results of an unbroken run.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ("gpu_call.sh", "gpu_take_in.sh", "gpu_ckpt_vault.sh", "vault_lib.sh", "ckpt_lib.sh", "gpu_ckpt_rest.sh")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("git") is None or shutil.which("bash") is None,
                                 reason="needs git and bash")]

SPEC = """\
study: sdo-cross-day
stages:
  - kind: dataset
    name: data
    data:
      roles: {pretrain: ["walker/*"], calibration: ["deepmimic/walk"], validation: ["deepmimic/run"]}
  - kind: pretrain
    name: predictor
    inputs: {data: data}
    model: {d_model: 16, heads: 2, enc_layers: 1, dec_layers: 1, ff_dim: 32, latent_dim: 8}
    train: {coarse_steps: 6, refine_train_steps: 4, checkpoint_every: 2}
    seed: 0
  - kind: calibration
    name: calibration
    inputs: {data: data, predictor: predictor}
  - kind: validation
    name: sweep
    inputs: {data: data, calibration: calibration}
    ppo: {total_timesteps: 64, num_envs: 4, num_steps: 2, num_minibatches: 2, checkpoint_every: 3}
    grid: {beta: [0.0, 0.1], lambda_ref: [2.0], tau_energy: [1.0], tau_distance: [0.5]}
    seeds: [0]
    resources: {group_size: 2}
    lock_file: locks/sweep.json
  - kind: formal
    name: formal
    inputs: {data: data, calibration: calibration, lock: sweep}
    ppo: {total_timesteps: 320, num_envs: 4, num_steps: 2, num_minibatches: 2, checkpoint_every: 3}
    seeds: [0]
    resources: {group_size: 2}
"""


def _env(**extra: str) -> dict[str, str]:
    return {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "HOME": "/nonexistent",
            "GIT_CONFIG_NOSYSTEM": "1", "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.invalid",
            "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@example.invalid",
            "SDO_STAGE_MODULES": str(REPO / "tests" / "_orchestrate_stages.py"), "SDO_CODE_VERSION": "test-cv",
            "JAX_PLATFORMS": "cpu", **extra}


def _sh(cwd: Path, *cmd: str, timeout: int = 180, **env: str) -> subprocess.CompletedProcess:
    r = subprocess.run(list(cmd), cwd=cwd, env=_env(**env), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}: rc {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def _sdo_run(cwd: Path, store: Path, only: str, step_s: str) -> None:
    _sh(cwd, sys.executable, "-m", "sdo.orchestrate.cli", "experiments/x.yaml", "--only", only, "--store", str(store),
        "--executor", "inprocess", "--no-mlflow", "--no-report", SDO_FAKE_STEP_S=step_s)


def _call(cwd: Path, tmp: Path, machine: str, out: Path, deadline: int, step_s: str) -> str:
    out.mkdir()
    r = _sh(cwd, "bash", "scripts/gpu_call.sh", "formal", OUT=str(out), SKIP_INSTALL="1", CKPT="1",
            SPEC="experiments/x.yaml", DEADLINE_S=str(deadline), SDO_FAKE_STEP_S=step_s,
            GPU_STORE_DIR=str(tmp / machine / "store"), GPU_PARTS_DIR=str(tmp / machine / "parts"),
            STAGE_DIR=str(tmp / machine / "stage"))
    return r.stdout


def _formal_runs(store: Path) -> dict[str, dict]:
    out = {}
    for d in store.iterdir():
        if (d / "config.json").is_file() and json.loads((d / "config.json").read_text())["stage"] == "formal":
            res = d / "results.json"
            out[d.name] = {"status": json.loads((d / "status.json").read_text()),
                           "results": json.loads(res.read_text()) if res.is_file() else None}
    return out


def make_tree(root: Path) -> Path:
    """A working tree with the GPU-call scripts and the test study's spec (experiments/x.yaml)."""
    (root / "scripts").mkdir(parents=True)
    (root / "experiments").mkdir()
    for s in SCRIPTS:
        shutil.copy(REPO / "scripts" / s, root / "scripts" / s)
    (root / "experiments" / "x.yaml").write_text(SPEC)
    return root


def test_a_formal_group_resumes_on_another_day_from_what_landed(tmp_path):
    day1 = make_tree(tmp_path / "day1")
    (day1 / ".gitignore").write_text("/gpu_store/\n/gpu_ckpt/\n/gpu_ckpt_*/\n/gpu_calls/\n/gpu_policies/\n")
    local = tmp_path / "local"
    # the upstream stages on this CPU (fast), the formal stage's store what the call carries
    _sdo_run(day1, local / "runs", "sweep", "0.001")
    (day1 / "gpu_store").mkdir()
    with tarfile.open(day1 / "gpu_store" / "store.tar.gz", "w:gz") as t:
        t.add(local / "runs", arcname="runs")
    _sh(day1, "git", "init", "-q", "-b", "main")
    _sh(day1, "git", "add", "-A")
    _sh(day1, "git", "commit", "-qm", "the study, its lock")

    # day 1: the call's deadline cuts the formal group (40 updates at 1 s each) after ~30 s
    log1 = _call(day1, tmp_path, "machine1", tmp_path / "out1", 31, "1.0")
    assert "checkpoints: 2 run(s) in 1 part(s)" in log1, log1[-2000:]
    _sh(day1, "bash", "scripts/gpu_take_in.sh", str(tmp_path / "out1"), str(local), "day1",
        KEEP="reports/x/store.tar.gz")
    cut = _formal_runs(local / "runs")
    assert len(cut) == 2 and all(r["status"]["status"] == "partial" for r in cut.values())
    _sh(day1, "git", "add", "reports/x/store.tar.gz")
    _sh(day1, "git", "commit", "-qm", "day 1's store")
    _sh(day1, "bash", "scripts/gpu_ckpt_vault.sh", "keep", "day1")

    # day 2: a fresh clone; its gpu_store/ is made from the committed store alone
    day2 = tmp_path / "day2"
    _sh(tmp_path, "git", "clone", "-q", str(day1), str(day2))
    assert not (day2 / "gpu_ckpt").exists() and not (day2 / "gpu_store").exists()
    (day2 / "gpu_store").mkdir()
    shutil.copy(day2 / "reports/x/store.tar.gz", day2 / "gpu_store" / "store.tar.gz")
    _sh(day2, "bash", "scripts/gpu_ckpt_vault.sh", "restore")
    # the staging call copies gpu_ckpt_a/ to the machine; the stage's own call carries no gpu_ckpt/
    stage = tmp_path / "machine2" / "stage"
    stage.mkdir(parents=True)
    for p in (day2 / "gpu_ckpt_a").iterdir():
        shutil.copy(p, stage / p.name)
    shutil.rmtree(day2 / "gpu_ckpt")
    shutil.rmtree(day2 / "gpu_ckpt_a")
    log2 = _call(day2, tmp_path, "machine2", tmp_path / "out2", 120, "0.01")
    assert "restored 1 checkpoint part(s)" in log2, log2[-2000:]
    _sh(day2, "bash", "scripts/gpu_take_in.sh", str(tmp_path / "out2"), str(local), "day2")
    done = _formal_runs(local / "runs")
    assert set(done) == set(cut)
    for key, run in done.items():
        st = run["status"]
        assert st["status"] == "done" and st["attempts"] == 2, (key, st)
        assert 0 < st["resumed_from"] < 40, (key, st)  # from day 1's checkpoint, not from update 0

    # the same runs unbroken, on this CPU: the resumed ones end identical
    ref = tmp_path / "ref"
    shutil.copytree(local / "runs", ref / "runs", ignore=lambda d, names: [n for n in names if n in done])
    _sdo_run(day1, ref / "runs", "formal", "0.001")
    unbroken = _formal_runs(ref / "runs")
    assert {k: r["results"] for k, r in unbroken.items()} == {k: r["results"] for k, r in done.items()}
    assert all(r["status"]["attempts"] == 1 for r in unbroken.values())
