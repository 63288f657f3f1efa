"""A run resumed at its last update trains nothing in its last process, so that process's results hold
no final training metric (2026-12-24: 8 of 24 powered_std05 sdo runs and 12 of 24 validation runs had no
sdo bonus in runs.csv). The report then takes the last logged update's value, and only when the log
reaches the run's last update; the current stage code takes it from the log itself."""
from types import SimpleNamespace as NS

from sdo.orchestrate.report_source import _run_rows
from sdo.orchestrate.store import RunStore
from sdo.stages import _last_logged


def _stored(store, key, updates, logged, final=None):
    rd = store.run(key)
    rd.init({"stage": "powered_std05", "config": {}})
    for step in logged:
        rd.append_metrics(step, {"train/mimic_return": 10.0 + step, "train/sdo_bonus": 1e-3 * step})
    rd.write_results({"eval_return": 50.0, "total_timesteps": 100 * updates, "updates": updates,
                      "train_mimic_return_final": final, "train_sdo_bonus_final": final})
    rd.set_status("done")
    return NS(key=key, stage="powered_std05", kind="formal", condition="sdo", seed=int(key[-1]),
              status="done", round=None, config={"sdo": {}}, params={})


def test_final_training_metrics_come_from_the_log_when_the_last_process_trained_none(tmp_path):
    store = RunStore(tmp_path / "runs")
    runs = [_stored(store, "run1", 3, [1, 2, 3]),             # resumed at update 3: results say None
            _stored(store, "run2", 3, [1, 2, 3], final=0.5),  # trained in one go: its own value stays
            _stored(store, "run3", 3, [1, 2])]                # the log stops short: nothing is made up
    rows, curves, _ = _run_rows(NS(stages={"powered_std05": NS(kind="formal", runs=runs)}), store)
    by = {r["run_key"]: r for r in rows}
    assert by["run1"]["train_sdo_bonus_final"] == 3e-3 and by["run1"]["train_mimic_return_final"] == 13.0
    assert by["run2"]["train_sdo_bonus_final"] == 0.5
    assert by["run3"]["train_sdo_bonus_final"] is None
    assert sum(c["run_key"] == "run1" and c["metric"] == "train/sdo_bonus" for c in curves) == 3


def test_the_stage_code_reads_the_last_logged_update(tmp_path):
    store = RunStore(tmp_path / "runs")
    rd = store.run("k")
    rd.init({"stage": "s"})
    assert _last_logged(NS(rundir=rd)) == {}
    for step in (2, 1, 3):
        rd.append_metrics(step, {"train/sdo_bonus": float(step)})
    assert _last_logged(NS(rundir=rd))["train/sdo_bonus"] == 3.0
