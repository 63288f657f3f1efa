"""A run's processes, each kept in status.json's history: which device each attempt ran on and how long
it lived, so that a run resumed on another GPU type (2026-12-24: twelve validation runs trained on an H100
and finished on an H200) says so in its results, and its wall time counts every attempt."""
import time
from types import SimpleNamespace as NS

import pytest

from sdo.orchestrate.report_source import _run_rows
from sdo.orchestrate.store import RunStore
from sdo.stages import _attempts_summary


def test_each_attempt_is_kept_with_what_the_stage_noted(tmp_path):
    rd = RunStore(tmp_path).run("k")
    rd.init({"kind": "x"})
    rd.note_attempt(device="gpu:A")  # nothing running: nothing to note
    assert rd.history() == []
    rd.set_status("running", resumed_from=None)
    rd.note_attempt(device="gpu:A")
    rd.write_progress(40, 100, {"phase": "training", "sps": 250.0})
    rd.set_status("partial", reason="interrupted")
    rd.set_status("running", resumed_from=10)
    rd.note_attempt(device="gpu:B")
    rd.set_status("done")
    h = rd.history()
    assert [e["attempt"] for e in h] == [1, 2] and rd.status()["attempts"] == 2
    assert [e["device"] for e in h] == ["gpu:A", "gpu:B"]
    assert [e["status"] for e in h] == ["partial", "done"]
    assert [e["resumed_from"] for e in h] == [None, 10]
    # how far and how fast the first got, from its last progress report; the second reported nothing
    assert (h[0]["reached"], h[0]["sps"]) == (40, 250.0) and "reached" not in h[1] and "sps" not in h[1]
    assert all(e["ended"] >= e["started"] for e in h) and h[1]["started"] >= h[0]["ended"]
    rd.note_attempt(device="gpu:C")  # after the run ended: no change
    assert rd.history()[-1]["device"] == "gpu:B"


def test_a_killed_attempt_ends_at_its_last_progress_report(tmp_path):
    rd = RunStore(tmp_path).run("k")
    rd.init({"kind": "x"})
    rd.set_status("running")
    started = rd.history()[0]["started"]
    time.sleep(0.01)
    rd.write_progress(5, 10, {"sps": 99.5})
    last_seen = rd.progress()["time"]
    time.sleep(0.01)
    rd.set_status("running", resumed_from=5)  # the first process was SIGKILLed: nobody closed its entry
    first = rd.history()[0]
    assert first["status"] == "killed" and first["ended"] == last_seen and first["ended"] >= started
    assert (first["reached"], first["sps"]) == (5, 99.5)
    assert "ended" not in rd.history()[1]


def test_attempts_summary_counts_every_process():
    hist = [{"started": 100.0, "ended": 160.0, "device": "cuda:NVIDIA H100", "sps": 99000.0},
            {"started": 200.0, "ended": 230.0, "device": "cuda:NVIDIA H100"},
            {"started": 300.0}]  # this process: still running
    s = _attempts_summary(hist, "cuda:NVIDIA H200", 12.5, 106000.0)
    assert s == {"devices": ["cuda:NVIDIA H100", "cuda:NVIDIA H200"], "attempts": 3, "wall_s_total": pytest.approx(102.5),
                 "sps_by_attempt": [99000.0, None, 106000.0]}
    # a run stored before the history was kept: this process alone
    assert _attempts_summary([], "cpu:cpu", 3.0) == {"devices": ["cpu:cpu"], "attempts": 1, "wall_s_total": 3.0,
                                                     "sps_by_attempt": [None]}


def test_the_report_names_every_device_a_run_ran_on(tmp_path):
    store = RunStore(tmp_path / "runs")
    runs = []
    for key, res in (("r1", {"device": "cuda:H200", "devices": ["cuda:H100", "cuda:H200"], "wall_s_total": 9.0}),
                     ("r2", {"device": "cuda:H200"})):  # stored before 2026-12-24: the last device only
        rd = store.run(key)
        rd.init({"stage": "validation", "config": {}})
        rd.write_results({"eval_return": 1.0, "total_timesteps": 10, **res})
        rd.set_status("done")
        runs.append(NS(key=key, stage="validation", kind="formal", condition="sdo", seed=0, status="done",
                       round=None, config={"sdo": {}}, params={}))
    rows, _, extra = _run_rows(NS(stages={"validation": NS(kind="formal", runs=runs)}), store)
    by = {r["run_key"]: r for r in rows}
    assert by["r1"]["devices"] == "cuda:H100 + cuda:H200" and by["r1"]["wall_s_total"] == 9.0
    assert by["r2"]["devices"] == "cuda:H200"
    assert extra["devices"] == {"cuda:H100", "cuda:H200"}
    assert extra["stages"]["validation"]["devices"] == {"cuda:H100", "cuda:H200"}
