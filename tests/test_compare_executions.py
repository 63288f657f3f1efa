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
