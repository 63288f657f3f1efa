"""scripts/crosscheck.py on a small hand-made run store (no JAX, no training)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import crosscheck  # noqa: E402

CFG = {"env": {"substeps": 5}, "ppo": {"total_timesteps": 100}, "sdo": {"beta": 0.05}}


def _run(store: Path, key: str, stage: str, cond: str, seed: int, ret: float, curve: list[float],
         config: dict | None = None, status: str = "done") -> None:
    d = store / key
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(dict(stage=stage, condition=cond, seed=seed, code_version="v",
                                                   config=config or CFG)))
    (d / "status.json").write_text(json.dumps(dict(status=status)))
    (d / "results.json").write_text(json.dumps(dict(eval_return=ret, eval_episode_length=10.0, group_size=1,
                                                    device="cpu")))
    (d / "metrics.jsonl").write_text("".join(json.dumps({"step": i + 1, "train/mimic_return": y,
                                                         "train/sps": 100.0 + i + len(key)}) + "\n"
                                             for i, y in enumerate(curve)))


def test_pairs_identical_differing_and_unmatched(tmp_path):
    s = tmp_path / "runs"
    _run(s, "a0", "diagnostic", "baseline", 0, 5.0, [1.0, 2.0])
    _run(s, "b0", "formal", "baseline", 0, 5.0, [1.0, 2.0])           # identical (sps differ: ignored)
    _run(s, "a1", "diagnostic", "sdo", 1, 5.0, [1.0, 2.0])
    _run(s, "b1", "formal", "sdo", 1, 6.0, [1.0, 2.5])                # differs from update 2
    _run(s, "a2", "diagnostic", "sdo", 2, 5.0, [1.0], config={**CFG, "ppo": {"total_timesteps": 50}})
    _run(s, "b2", "formal", "sdo", 2, 5.0, [1.0])                     # settings differ -> unmatched
    _run(s, "a3", "diagnostic", "ungated", 0, 5.0, [1.0])             # no partner: ignored
    _run(s, "b4", "formal", "baseline", 4, 5.0, [1.0], status="running")
    out = crosscheck.crosscheck(s, "diagnostic", "formal")
    assert out["n_pairs"] == 2 and out["n_identical"] == 1
    by = {(p["condition"], p["seed"]): p for p in out["pairs"]}
    same, diff = by[("baseline", 0)], by[("sdo", 1)]
    assert same["all_results_identical"] and same["first_differing_update"] is None
    assert not diff["all_results_identical"] and diff["first_differing_update"] == 2
    assert diff["results"]["eval_return"]["diff"] == pytest.approx(1.0)
    assert diff["max_rel_diff_train_mimic_return"] == pytest.approx(0.25)
    assert out["unmatched"] == [dict(condition="sdo", seed=2, key="a2", differing_fields=["ppo.total_timesteps"])]


def test_cli_writes_json_and_rejects_bad_input(tmp_path):
    s = tmp_path / "runs"
    _run(s, "a0", "diagnostic", "baseline", 0, 5.0, [1.0])
    _run(s, "b0", "formal", "baseline", 0, 5.0, [1.0])
    out = tmp_path / "x" / "cc.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "crosscheck.py"), "--store", str(s), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["n_identical"] == 1
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "crosscheck.py"), "--store", str(tmp_path / "nope")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--store" in bad.stderr
    none = subprocess.run([sys.executable, str(ROOT / "scripts" / "crosscheck.py"), "--store", str(s),
                           "--stages", "validation", "formal"], capture_output=True, text=True)
    assert none.returncode == 2 and "no finished runs" in none.stderr and "Traceback" not in none.stderr
