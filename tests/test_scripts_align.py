"""`scripts/gpu_call.sh` with ALIGN=1: a group whose runs resume from different checkpoint steps.

A kill while a group's checkpoints were being written (2026-12-25, paper_gpu call 43) leaves some runs
one checkpoint ahead, and only the newest checkpoint of each came back, so the runs ahead cannot roll
back. The pinned code then trains the two sets one after the other as two programs; the align pass
brings the runs behind to the next checkpoint first, so the call's main pass trains them as one program.
Rehearsed on the CPU with the engine's test stages in their group-program mode
(tests/_orchestrate_stages.py, SDO_FAKE_GROUP_PROGRAM=1).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

from test_scripts_cross_day import _env, _formal_runs, _sdo_run, make_tree

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")]


def _tree(tmp: Path) -> Path:
    return make_tree(tmp / "w")


def _call(w: Path, tmp: Path, out: Path, deadline: int, **env: str) -> subprocess.CompletedProcess:
    out.mkdir()
    return subprocess.run(["bash", "scripts/gpu_call.sh", "formal"], cwd=w, capture_output=True, text=True, timeout=240,
                          env=_env(OUT=str(out), SKIP_INSTALL="1", CKPT="1", SPEC="experiments/x.yaml",
                                   DEADLINE_S=str(deadline), GPU_STORE_DIR=str(tmp / "m" / "store"),
                                   GPU_PARTS_DIR=str(tmp / "m" / "parts"), STAGE_DIR=str(tmp / "m" / "stage"), **env))


def _logs(out: Path) -> str:
    with tarfile.open(out / "logs.tar.gz") as t:
        return t.extractfile("./wall.txt").read().decode()


def _ckpt_steps(run: Path) -> list[int]:
    return sorted(int(p.name.split("-")[1].split(".")[0]) for p in (run / "checkpoints").glob("ckpt-*"))


def test_a_group_left_at_two_checkpoint_steps_trains_as_one_program_again(tmp_path):
    w = _tree(tmp_path)
    local = tmp_path / "local"
    _sdo_run(w, local / "runs", "sweep", "0.001")
    (w / "gpu_store").mkdir()
    with tarfile.open(w / "gpu_store" / "store.tar.gz", "w:gz") as t:
        t.add(local / "runs", arcname="runs")
    # call 1: the deadline cuts the formal group (40 updates at 1 s, a checkpoint every 3) after ~30 s
    r1 = _call(w, tmp_path, tmp_path / "out1", 31, SDO_FAKE_STEP_S="1.0", SDO_FAKE_GROUP_PROGRAM="1")
    assert r1.returncode == 0, r1.stdout[-2000:] + r1.stderr[-2000:]
    runs = tmp_path / "m" / "store" / "runs"
    formal = sorted(_formal_runs(runs))
    assert len(formal) == 2
    ahead, behind = (runs / k for k in formal)
    s = _ckpt_steps(ahead)
    assert len(s) == 2 and s == _ckpt_steps(behind) and 0 < s[0] < s[1] < 40 and s[1] - s[0] == 3, s
    # what such a kill leaves once only the newest checkpoint of each run came back: one run a
    # checkpoint ahead of the other, neither able to go back to the other's step
    for p in (ahead / "checkpoints").glob(f"ckpt-{s[0]:012d}.*"):
        p.unlink()
    for p in (behind / "checkpoints").glob(f"ckpt-{s[1]:012d}.*"):
        p.unlink()

    # the compile outlasts GRACE_S: a stop sent to `timeout` instead of the stage would have it killed
    r2 = _call(w, tmp_path, tmp_path / "out2", 200, ALIGN="1", SDO_FAKE_GROUP_PROGRAM="1",
               SDO_FAKE_COMPILE_S="4", SDO_FAKE_STEP_S="0.5", MIN_GRACE_S="1", GRACE_S="2")
    assert r2.returncode == 0, r2.stdout[-2000:] + r2.stderr[-2000:]
    wall = _logs(tmp_path / "out2")
    assert f"align formal: 1 run(s) at step {s[0]}, the others at {s[1]}" in wall, wall
    assert f"align formal: all 2 run(s) at step {s[1]}" in wall, wall
    done = _formal_runs(runs)
    assert all(r["status"]["status"] == "done" for r in done.values()), done
    # the last program trained both runs together (without the align pass: the run behind alone, to
    # the end, then the run ahead alone)
    for k in formal:
        assert sorted(json.loads((runs / k / "env-seen.json").read_text())["group"]) == formal
    # and their numbers are an unbroken run's
    ref = tmp_path / "ref"
    shutil.copytree(local / "runs", ref / "runs")
    _sdo_run(w, ref / "runs", "formal", "0.001")
    assert {k: r["results"] for k, r in _formal_runs(ref / "runs").items()} == \
        {k: r["results"] for k, r in done.items()}


def test_a_checkpointed_call_refuses_a_grace_too_short_to_write_the_checkpoints(tmp_path):
    w = _tree(tmp_path)
    r = _call(w, tmp_path, tmp_path / "out", 60, GRACE_S="30")
    assert r.returncode == 2
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: GRACE_S=30: with CKPT=1") and "GRACE_S >= 60" in lines[-1], r.stdout
    assert not (tmp_path / "m" / "store" / "runs").exists() or not any((tmp_path / "m" / "store" / "runs").iterdir())
