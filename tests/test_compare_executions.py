"""scripts/compare_executions.py: where two executions of the same updates part, and by how much."""
from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_executions.py"


def _write(store: Path, other: Path, part_at: int | None) -> None:
    rows = []
    for key in ("aaaa", "bbbb"):
        (store / key).mkdir(parents=True)
        with open(store / key / "metrics.jsonl", "w") as f:
            for s in range(1, 31):
                mine = {"step": s, "train/mimic_return": 100.0 + s, "train/sps": 1.0}
                f.write(json.dumps(mine) + "\n")
                if s > 10:
                    o = dict(mine, **{"train/sps": 2.0})  # a different speed is not a different run
                    if part_at is not None and s >= part_at and key == "bbbb":
                        o["train/mimic_return"] += 3.0
                    rows.append({"run": key, **o})
    with gzip.open(other, "wt") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def test_finds_the_first_differing_update_and_the_gap(tmp_path):
    _write(tmp_path / "runs", tmp_path / "o.jsonl.gz", part_at=25)
    out = tmp_path / "cmp.json"
    r = _run("--store", str(tmp_path / "runs"), "--other", str(tmp_path / "o.jsonl.gz"), "--from-update", "10", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["runs"]["aaaa"]["first_differing_update"] is None
    assert res["runs"]["bbbb"]["first_differing_update"] == 25
    assert res["runs"]["bbbb"]["updates"] == [11, 30]
    # updates 21-30: six of the ten are 3.0 higher in the other execution
    assert abs(res["runs"]["bbbb"]["mimic_return_last10_diff"] + 1.8) < 1e-9
    assert res["summary"]["identical_runs"] == 1


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    _write(tmp_path / "runs", tmp_path / "o.jsonl.gz", part_at=None)
    r = _run("--store", str(tmp_path / "runs"), "--other", str(tmp_path / "o.jsonl.gz"), "--from-update", "25")
    assert r.returncode == 2 and "need 10" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "runs" / "bbbb" / "metrics.jsonl").unlink()
    r = _run("--store", str(tmp_path / "runs"), "--other", str(tmp_path / "o.jsonl.gz"), "--from-update", "10")
    assert r.returncode == 2 and "bbbb" in r.stderr and "Traceback" not in r.stderr
    r = _run("--store", str(tmp_path / "nope"), "--other", str(tmp_path / "o.jsonl.gz"))
    assert r.returncode == 2 and "--store" in r.stderr


def _store(root: Path, stage: str, shift: float, keys: dict[tuple[str, int], str]) -> None:
    """A run store with one stage's runs (condition, seed) -> key, logging updates 1-30."""
    for (cond, seed), key in keys.items():
        (root / key).mkdir(parents=True)
        (root / key / "config.json").write_text(json.dumps({"stage": stage, "condition": cond, "seed": seed}))
        with open(root / key / "metrics.jsonl", "w") as f:
            for s in range(1, 31):
                f.write(json.dumps({"step": s, "train/mimic_return": 10.0 * seed + s + (shift if s > 20 else 0.0),
                                    "train/sps": 1.0}) + "\n")
    # a run that logs no training metrics (a predictor) is never matched
    (root / "pred").mkdir(exist_ok=True)
    (root / "pred" / "config.json").write_text(json.dumps({"stage": "predictor", "condition": None, "seed": 0}))
    (root / "pred" / "metrics.jsonl").write_text(json.dumps({"step": 1, "pretrain/loss": 1.0}) + "\n")


def test_pairs_two_stages_by_condition_and_seed(tmp_path):
    runs = tmp_path / "runs"
    _store(runs, "formal", 0.0, {("baseline", 0): "fb0", ("baseline", 1): "fb1", ("sdo", 0): "fs0"})
    _store(runs, "formal_live", 2.0, {("baseline", 0): "lb0", ("baseline", 1): "lb1", ("sdo", 0): "ls0"})
    out = tmp_path / "cmp.json"
    r = _run("--store", str(runs), "--other", str(runs), "--pair", "formal=formal_live", "--condition", "baseline",
             "--from-update", "0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert sorted(res["runs"]) == ["fb0", "fb1"]
    assert res["runs"]["fb0"]["other_run"] == "lb0" and res["runs"]["fb1"]["other_run"] == "lb1"
    assert res["runs"]["fb0"]["first_differing_update"] == 21
    assert abs(res["runs"]["fb1"]["mimic_return_last10_diff"] + 2.0) < 1e-9  # updates 21-30 all 2.0 lower here
    # up to update 20 the two stages log the same numbers
    r = _run("--store", str(runs), "--other", str(runs), "--pair", "formal=formal_live", "--from-update", "0",
             "--upto-update", "20", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert sorted(res["runs"]) == ["fb0", "fb1", "fs0"] and res["summary"]["identical_runs"] == 3
    assert res["runs"]["fb0"]["updates"] == [1, 20]


def test_another_store_as_a_tar_by_key(tmp_path):
    import tarfile
    a, b = tmp_path / "a" / "runs", tmp_path / "b" / "runs"
    _store(a, "formal", 0.0, {("baseline", 0): "k0", ("sdo", 0): "k1"})
    _store(b, "formal", 1.0, {("baseline", 0): "k0", ("sdo", 0): "k1"})
    tgz = tmp_path / "b.tar.gz"
    with tarfile.open(tgz, "w:gz") as tf:
        tf.add(b, arcname="runs")
    out = tmp_path / "cmp.json"
    r = _run("--store", str(a), "--other", str(tgz), "--from-update", "0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert sorted(res["runs"]) == ["k0", "k1"] and res["other"] == "b.tar.gz"
    assert all(abs(x["mimic_return_last10_diff"] + 1.0) < 1e-9 for x in res["runs"].values())


def test_pair_errors_are_one_line(tmp_path):
    runs = tmp_path / "runs"
    _store(runs, "formal", 0.0, {("baseline", 0): "fb0", ("baseline", 3): "fb3"})
    _store(runs, "formal_live", 0.0, {("baseline", 0): "lb0"})
    cases = [
        (["--pair", "formal=formal_live"], "seed 3"),            # no partner for seed 3
        (["--pair", "formal"], "STAGE=OTHER_STAGE"),             # malformed
        (["--pair", "nope=formal_live"], "no run of stage nope"),
        (["--upto-update", "0"], "--upto-update"),
    ]
    for extra, needle in cases:
        r = _run("--store", str(runs), "--other", str(runs), "--from-update", "0", *extra)
        assert r.returncode == 2, (extra, r.stdout)
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, (extra, r.stderr)
    rows = tmp_path / "o.jsonl"
    rows.write_text(json.dumps({"run": "fb0", "step": 1, "train/mimic_return": 1.0}) + "\n")
    r = _run("--store", str(runs), "--other", str(rows), "--pair", "formal=formal_live")
    assert r.returncode == 2 and "needs a run store" in r.stderr


def test_as_condition_reads_a_stage_own_pairs(tmp_path):
    runs = tmp_path / "runs"
    _store(runs, "formal", 0.0, {("baseline", 0): "fb0", ("baseline", 1): "fb1"})
    _store(tmp_path / "tmp", "formal", 4.0, {("sdo", 0): "fs0", ("sdo", 1): "fs1"})
    for k in ("fs0", "fs1"):
        (tmp_path / "tmp" / k).rename(runs / k)
    out = tmp_path / "cmp.json"
    r = _run("--store", str(runs), "--other", str(runs), "--pair", "formal=formal", "--condition", "sdo",
             "--as-condition", "baseline", "--from-update", "0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert {k: v["other_run"] for k, v in res["runs"].items()} == {"fs0": "fb0", "fs1": "fb1"}
    assert all(abs(v["mimic_return_last10_diff"] - 4.0) < 1e-9 for v in res["runs"].values())
    r = _run("--store", str(runs), "--other", str(runs), "--as-condition", "baseline", "--from-update", "0")
    assert r.returncode == 2 and "needs --pair" in r.stderr
