"""The report's stage rows say how far a stage's unfinished runs trained (issue 19: a 300M-step stage
spans working days with its checkpoints kept outside the committed store, where its runs plan as todo)."""
from types import SimpleNamespace as NS

from analysis.headline import _stage_line
from sdo.orchestrate.report_source import stage_rows
from sdo.orchestrate.store import RunStore


def _run(key, status):
    return NS(key=key, status=status)


def test_stage_rows_report_the_env_steps_unfinished_runs_logged(tmp_path):
    store = RunStore(tmp_path / "runs")
    for key, done in (("aaaa", 40.0), ("bbbb", 20.0)):
        rd = store.run(key)
        rd.set_status("partial", reason="interrupted")
        rd.write_progress(done, 100.0, {"phase": "training", "unit": "env-steps"})
    fin = store.run("cccc")
    fin.set_status("done")
    fin.write_progress(100.0, 100.0, {"phase": "training", "unit": "env-steps"})  # finished: not counted
    odd = store.run("dddd")
    odd.set_status("partial")
    odd.write_progress(3.0, 5.0, {"phase": "compiling", "unit": "updates"})  # not env-steps: not counted
    sp = NS(name="formal_live", kind="formal", status="todo", lock=None,
            runs=[_run("aaaa", "todo"), _run("bbbb", "todo"), _run("cccc", "done"), _run("dddd", "todo"),
                  _run(None, "waiting")])
    for r in sp.runs:
        r.config = {"ppo": {"total_timesteps": 100}}
    sp.runs[3].config = {"ppo": {"total_timesteps": 50}}  # dddd logged no env-steps: 0 of its 50
    other = NS(name="diagnostic", kind="diagnostic", status="todo", lock=None, runs=[_run("eeee", "todo")])
    rows = stage_rows(NS(stages={"formal_live": sp, "diagnostic": other}), store)
    # aaaa 40 + bbbb 20 of 100 each, dddd 0 of 50, the waiting run 0 of 100
    assert (rows[0]["logged_steps"], rows[0]["planned_steps"]) == (60.0, 350.0)
    assert rows[0]["done"] == 1 and rows[0]["runs"] == 5
    assert rows[1]["logged_steps"] is None and rows[1]["planned_steps"] is None  # nothing logged
    line = _stage_line(rows[0])
    assert line.startswith("formal_live todo (1/5 runs, ") and \
        line.endswith(", 17 % of the unfinished runs' env-steps logged)"), line
    assert _stage_line(rows[1]) == "diagnostic todo (0/1 runs)"


def test_stage_line_says_when_resumed_runs_fall_outside_the_wall(tmp_path):
    # the store keeps a run's last start only: a stage whose runs resumed has a window that misses
    # their earlier processes, and its line says so and how many
    store = RunStore(tmp_path / "runs")
    once, again = store.run("aaaa"), store.run("bbbb")
    once.set_status("running", resumed_from=None)
    once.set_status("done")
    again.set_status("running", resumed_from=None)
    again.set_status("partial", reason="interrupted")
    again.set_status("running", resumed_from=30)
    again.set_status("done")
    sp = NS(name="validation", kind="validation", status="todo", lock=None,
            runs=[_run("aaaa", "done"), _run("bbbb", "done")])
    fresh = NS(name="formal", kind="formal", status="done", lock=None, runs=[_run("aaaa", "done")])
    rows = stage_rows(NS(stages={"validation": sp, "formal": fresh}), store)
    assert rows[0]["resumed"] == 1 and rows[1]["resumed"] == 0
    assert " wall, not counting the earlier processes of 1 resumed runs" in _stage_line(rows[0])
    assert "resumed" not in _stage_line(rows[1]) and rows[1]["wall_s"] is not None
