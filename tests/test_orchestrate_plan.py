"""Plan-level behaviour: coarse-to-fine refinement, paper-scale dry-run speed without jax."""
import subprocess
import sys
import textwrap
import time

import pytest

from sdo.orchestrate import refine_axis
from sdo.orchestrate.plan import select_best


def test_refine_axis():
    assert refine_axis([0.0, 0.1], 0.1, 3, 0.5) == [0.05, 0.075, 0.1]  # clipped to the coarse range
    assert refine_axis([0.0, 0.05, 0.1, 0.2], 0.05, 3, 0.5) == [0.025, 0.05, 0.075]
    assert refine_axis([2.0], 2.0, 5, 0.5) == [2.0]  # a fixed axis stays fixed
    assert refine_axis([1.0, 2.0, 4.0], 2.0, 5, 0.25) == [1.5, 1.75, 2.0, 2.25, 2.5]


def test_select_best_skips_failed_cells():
    t = [{"eligible": True, "mean_eval_return": 1.0, "beta": 0.0},
         {"eligible": False, "mean_eval_return": 9.0, "beta": 1.0},
         {"eligible": True, "mean_eval_return": 2.0, "beta": 0.1},
         {"eligible": True, "mean_eval_return": 2.0, "beta": 0.2}]
    assert select_best(t)["beta"] == 0.1  # ties: the earlier cell
    assert select_best([t[1]]) is None


PAPER = textwrap.dedent("""
    study: sdo-paper
    stages:
      - kind: dataset
        name: data
        data:
          roles: {pretrain: ["walker/*", "deepmimic/*"], calibration: ["deepmimic/walk"], validation: ["deepmimic/run"]}
      - {kind: pretrain, name: predictor, inputs: {data: data}, resources: {num_gpus: 1}}
      - {kind: calibration, name: calibration, inputs: {data: data, predictor: predictor}}
      - kind: validation
        name: sweep
        inputs: {data: data, calibration: calibration}
        grid: {beta: [0.0, 0.025, 0.05, 0.1, 0.2], lambda_ref: [0.5, 1.0, 2.0, 4.0], tau_energy: [0.5, 1.0, 2.0],
               tau_distance: [0.25, 0.5, 1.0]}
        refine: {rounds: 2, points: 3}
        seeds: [0, 1, 2]
        resources: {num_gpus: 1, group_size: 12}
        lock_file: locks/sdo.json
      - {kind: diagnostic, name: diagnostic, inputs: {data: data, calibration: calibration, lock: sweep},
         ppo: {total_timesteps: 1000000}, resources: {num_gpus: 0.5, group_size: 9}}
      - {kind: formal, name: formal, inputs: {data: data, calibration: calibration, lock: sweep},
         resources: {num_gpus: 1, group_size: 10}}
""")


def test_paper_scale_dry_run_fast_and_jax_free(tmp_path):
    (tmp_path / "paper.yaml").write_text(PAPER)
    code = ("import sys, json, io, contextlib; from sdo.orchestrate.cli import main\n"
            "buf = io.StringIO()\n"
            "with contextlib.redirect_stdout(buf): rc = main(['--dry-run', '--json', 'paper.yaml'])\n"
            "p = json.loads(buf.getvalue())\n"
            "bad = [m for m in ('jax', 'mujoco', 'ray', 'mlflow', 'flax') if m in sys.modules]\n"
            "print(json.dumps([rc, len(p['runs']), p['counts'], bad]))\n")
    t = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    dt = time.monotonic() - t
    import json

    rc, n, counts, bad = json.loads(out)
    assert rc == 0 and bad == [] and counts == {"todo": 1, "waiting": 1047}
    # 180 cells x 3 seeds, 2 refine rounds of 3^4 cells x 3 seeds waiting, 3x3 diagnostic, 2x5 formal
    assert int(n) == 1 + 1 + 1 + 540 + 2 * 243 + 9 + 10
    assert dt < 10, dt
    r = subprocess.run([sys.executable, "-m", "sdo.orchestrate.cli", "--dry-run", "paper.yaml"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert r.returncode == 0 and "stage formal (formal): waiting, 10 runs" in r.stdout
    assert not (tmp_path / "runs").exists()
