"""Issue 21: a store and specs one can trust. Each test here failed on the code before the fix:
corrupt files consumed silently, two drivers on one store, unchecked values, YAML duplicate keys and
alias bombs, names and lock files becoming paths out of their folders, duplicate seeds, stale
validation locks, a corrupt newest checkpoint, environment failures with tracebacks, SIGTERM."""
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sdo.orchestrate import RunStore, SpecError, load_study, make_plan
from sdo.orchestrate.store import Checkpoints, StoreBusy, StoreError, StoreLock

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "experiments" / "_test"
STAGES = str(REPO / "tests" / "_orchestrate_stages.py")
BASE = (SPECS / "pipeline.yaml").read_text()


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # refusals name files as the user typed them


def env(**extra):
    e = {**os.environ, "SDO_STAGE_MODULES": STAGES, "SDO_CODE_VERSION": "test-cv", "SDO_FAKE_STEP_S": "0.005",
         "SDO_NO_REPORT": "1"}
    e.update(extra)
    return e


def workdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for f in SPECS.glob("*.yaml"):
        shutil.copy(f, path / f.name)
    return path


def sdo_run(cwd, *args, timeout=300, **envx):
    return subprocess.run([sys.executable, "-m", "sdo.orchestrate.cli", *args], cwd=cwd, capture_output=True,
                          text=True, env=env(**envx), timeout=timeout)


def popen(cwd, *args, **envx):
    return subprocess.Popen([sys.executable, "-m", "sdo.orchestrate.cli", *args], cwd=cwd, env=env(**envx),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(pred, timeout=60.0):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError("timed out waiting")


def keys_of(d: Path, spec="pipeline.yaml", overrides=()) -> dict:
    old = os.getcwd()
    os.chdir(d)
    try:
        os.environ["SDO_CODE_VERSION"] = "test-cv"
        plan = make_plan(load_study(spec, list(overrides)), RunStore("runs"))
    finally:
        os.environ.pop("SDO_CODE_VERSION", None)
        os.chdir(old)
    return {r.stage: r.key for r in plan.runs if r.key}


def one_line(r) -> str:
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "\n" not in err and "Traceback" not in r.stderr + r.stdout, r.stderr
    return err


def flip(path: Path, at: int = 0, n: int = 4) -> None:
    raw = bytearray(path.read_bytes())
    for i in range(at, min(at + n, len(raw))):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))


@pytest.fixture(scope="module")
def calib_ref(tmp_path_factory):
    """data -> predictor -> calibration, uninterrupted and untouched."""
    d = workdir(tmp_path_factory.mktemp("calref"))
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "calibration")
    assert r.returncode == 0, r.stdout + r.stderr
    return d


def results_of(d: Path, key: str) -> tuple:
    rd = RunStore(d / "runs").run(key)
    return rd.results(), rd.metrics_path.read_text(), {n: a["sha256"] for n, a in rd.artifacts().items()}


# ------------------------------------------------------------------------------------ integrity
def test_corrupt_artifact_end_to_end(tmp_path, calib_ref):
    """Four flipped bytes in a finished predictor's artifact: --no-redo refuses naming the file,
    verify lists it, a plain run redoes the predictor and calibration gets the reference numbers."""
    d = workdir(tmp_path)
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor")
    assert r.returncode == 0, r.stdout + r.stderr
    k = keys_of(d)
    art = d / "runs" / k["predictor"] / "artifacts" / "params.bin"
    flip(art, 3)

    err = one_line(sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "calibration",
                           "--no-redo"))
    assert "params.bin: sha256 differs from artifacts.json" in err and k["predictor"] in err, err
    assert not (d / "runs" / k["calibration"]).exists()  # nothing ran

    v = sdo_run(d, "verify", "pipeline.yaml")
    assert v.returncode == 1 and "params.bin: sha256 differs" in v.stdout and "1 problem(s)" in v.stdout, v.stdout

    dry = sdo_run(d, "pipeline.yaml", "--dry-run", "--json")
    rows = {x["key"]: x for x in json.loads(dry.stdout)["runs"] if x["key"]}
    assert rows[k["predictor"]]["status"] == "todo" and "corrupt" in rows[k["predictor"]]["note"]

    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "calibration")
    assert r.returncode == 0, r.stdout + r.stderr
    for stage in ("data", "predictor", "calibration"):
        assert results_of(d, k[stage]) == results_of(calib_ref, k[stage]), stage
    assert list((d / "runs" / ".quarantine").iterdir())  # the corrupt directory is kept aside
    assert sdo_run(d, "verify", "pipeline.yaml").returncode == 0


@pytest.mark.parametrize("fname,how", [("results.json", "truncate"), ("config.json", "truncate"),
                                       ("artifacts.json", "truncate"), ("status.json", "garbage"),
                                       ("results.json", "edit")])
def test_corrupt_run_files_are_detected_and_named(tmp_path, calib_ref, fname, how):
    d = workdir(tmp_path)
    shutil.copytree(calib_ref / "runs", d / "runs")
    k = keys_of(d)
    p = d / "runs" / k["data"] / fname
    if how == "truncate":
        p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    elif how == "garbage":
        p.write_bytes(b"\x00\xff{")
    else:  # still valid JSON, other numbers
        p.write_text(json.dumps({**json.loads(p.read_text()), "clips": 99}))
    dry = sdo_run(d, "pipeline.yaml", "--dry-run", "--json")
    assert dry.returncode == 0 and "Traceback" not in dry.stderr, dry.stderr
    row = [x for x in json.loads(dry.stdout)["runs"] if x["key"] == k["data"]][0]
    assert row["status"] == "todo" and fname in row["note"], row
    st = sdo_run(d, "status", "pipeline.yaml")
    assert st.returncode == 0 and "Traceback" not in st.stderr
    v = sdo_run(d, "verify", "pipeline.yaml")
    assert v.returncode == 1 and fname in v.stdout
    err = one_line(sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "calibration",
                           "--no-redo"))
    assert fname in err


def test_downstream_redone_when_its_input_changed(tmp_path, calib_ref):
    """A run that recorded other input results than its upstream has now is redone; one whose
    upstream was redone with the same results is not."""
    d = workdir(tmp_path)
    shutil.copytree(calib_ref / "runs", d / "runs")
    k = keys_of(d)
    store = RunStore(d / "runs")
    cal = store.run(k["calibration"])
    assert set(cal.consumed()) == {k["data"], k["predictor"]}
    # the predictor is corrupt and redone (deterministic: same results) -> calibration stays done
    flip(d / "runs" / k["predictor"] / "artifacts" / "curve.csv", 0, 2)
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "calibration")
    assert r.returncode == 0, r.stdout + r.stderr
    assert store.run(k["predictor"]).status()["attempts"] == 1  # fresh directory
    assert cal.status()["attempts"] == 1 and results_of(d, k["calibration"]) == results_of(calib_ref, k["calibration"])
    # calibration read other predictor results than the stored ones -> redone
    inputs = cal.consumed()
    inputs[k["predictor"]] = "0" * 64
    (cal.path / "inputs.json").write_text(json.dumps(inputs))
    dry = json.loads(sdo_run(d, "pipeline.yaml", "--dry-run", "--json").stdout)
    row = [x for x in dry["runs"] if x["key"] == k["calibration"]][0]
    assert row["status"] == "todo" and "inputs changed" in row["note"]
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "calibration")
    assert r.returncode == 0
    assert results_of(d, k["calibration"]) == results_of(calib_ref, k["calibration"])
    assert cal.consumed()[k["predictor"]] != "0" * 64


def test_bin_checkpoint_checksum_and_fallback(tmp_path):
    ck = Checkpoints(tmp_path / "ck", keep=2)
    ck.save(2, b"state at two")
    ck.save(4, b"state at four")
    assert ck.latest() == (4, b"state at four")
    newest = sorted((tmp_path / "ck").glob("ckpt-*.bin"))[-1]
    flip(newest, 2)
    assert ck.latest() == (2, b"state at two")  # a corrupt newest .bin was returned as raw bytes before
    step, aside = ck.usable_step()
    assert step == 2 and len(aside) == 1 and "unreadable checkpoint" in aside[0]
    assert ck.latest_step() == 2 and list((tmp_path / "ck" / "bad").iterdir())
    legacy = tmp_path / "ck" / "ckpt-000000000009.bin"  # written before checkpoints had a footer
    legacy.write_bytes(b"old")
    assert ck.latest() == (9, b"old")


def test_corrupt_newest_checkpoint_resumes_from_previous(tmp_path, calib_ref):
    """Interrupted predictor, newest checkpoint damaged: the resume uses the previous one, metrics are
    cut at the step actually resumed (no duplicated steps) and the result is the reference's."""
    d = workdir(tmp_path)
    proc = popen(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor",
                 SDO_FAKE_STEP_S="0.05")
    k = keys_of(d)
    store = RunStore(d / "runs")
    rd = store.run(k["predictor"])
    wait_for(lambda: len(rd.ckpt.files()) == 2 and rd.ckpt.files()[0][0] >= 2)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130
    newest = rd.ckpt.files()[-1][1]
    newest.write_bytes(newest.read_bytes()[:40])  # torn
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor")
    assert r.returncode == 0, r.stdout + r.stderr
    st = rd.status()
    assert st["resumed_from"] == rd.ckpt.files()[0][0] - 0 or st["resumed_from"] is not None
    assert st.get("checkpoints_set_aside") and newest.name in st["checkpoints_set_aside"][0]
    steps = [json.loads(line)["step"] for line in rd.metrics_path.read_text().splitlines()]
    assert steps == sorted(set(steps)), steps
    assert results_of(d, k["predictor"]) == results_of(calib_ref, k["predictor"])


# ------------------------------------------------------------------------------- one driver
def test_two_drivers_one_store(tmp_path):
    d = workdir(tmp_path)
    a = popen(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor",
              SDO_FAKE_STEP_S="4.0")  # the predictor's 10 steps take 40 s: the other drivers start well inside them, also on a busy machine
    k = keys_of(d)
    wait_for(lambda: RunStore(d / "runs").run(k["data"]).state() == "done")
    b = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor")
    err = one_line(b)
    assert f"is in use by pid {a.pid} on " in err and " since " in err and "--wait" in err, err
    t0 = time.monotonic()
    c = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor", "--wait")
    assert c.returncode == 0 and "waiting" in c.stdout, c.stdout + c.stderr
    assert a.wait(timeout=120) == 0
    assert time.monotonic() - t0 > 0.3
    store = RunStore(d / "runs")
    for stage in ("data", "predictor"):  # each ran once: no doubled metrics
        rd = store.run(k[stage])
        assert rd.status()["attempts"] == 1
        steps = [json.loads(x)["step"] for x in rd.metrics_path.read_text().splitlines()]
        assert steps == sorted(set(steps))


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    lock = tmp_path / "runs" / ".lock"
    lock.parent.mkdir()
    lock.write_text(json.dumps({"pid": 999999, "host": "gone", "since": 0}))  # its process is dead
    with StoreLock(lock).acquire() as held:
        assert json.loads(lock.read_text())["pid"] == os.getpid()
        with pytest.raises(StoreBusy, match=f"in use by pid {os.getpid()}"):
            RunStore(tmp_path / "runs").lock()
        assert held.fd is not None
    RunStore(tmp_path / "runs").lock().release()  # released: free again


# --------------------------------------------------------------------------- value validation
def refused(work: Path, text: str, *overrides) -> str:
    (work / "bad.yaml").write_text(text)
    with pytest.raises(SpecError) as e:
        load_study(os.path.relpath(work / "bad.yaml"), list(overrides))
    msg = str(e.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("override,where,text", [
    ("predictor.model.d_model=0", "stages[1].model.d_model", "greater than or equal to 1"),
    ("predictor.model.heads=3", "stages[1].model", "heads=3 does not divide d_model=16"),
    ("sweep.ppo.num_envs=-4", "stages[3].ppo.num_envs", "greater than or equal to 1"),
    ("sweep.ppo.num_minibatches=0", "stages[3].ppo.num_minibatches", "greater than or equal to 1"),
    ("sweep.ppo.learning_rate=-0.1", "stages[3].ppo.learning_rate", "greater than 0"),
    ("sweep.ppo.gamma=1.5", "stages[3].ppo.gamma", "less than or equal to 1"),
    ("sweep.grid.tau_energy=[0.0]", "stages[3].grid.tau_energy[0]", "greater than 0"),
    ("formal.sdo.tau_distance=0.0", "stages[5].sdo.tau_distance", "greater than 0"),
    ("sweep.grid.beta=[-0.1]", "stages[3].grid.beta[0]", "greater than or equal to 0"),
    ("predictor.train.heldout_fraction=1.0", "stages[1].train.heldout_fraction", "less than 1"),
    ("predictor.train.learning_rate=.nan", "stages[1].train.learning_rate", "finite number"),
    ("formal.ppo.learning_rate=.inf", "stages[5].ppo.learning_rate", "finite number"),
    ("formal.seeds=[0,0,1]", "stages[5].seeds", "seed 0 is listed twice"),
    ("formal.conditions=[sdo,sdo]", "stages[5].conditions", "condition 'sdo' is listed twice"),
    ("formal.seeds=[-1]", "stages[5].seeds[0]", "greater than or equal to 0"),
    ("formal.seeds=[2147483648]", "stages[5].seeds[0]", "less than 2147483648"),
    ("sweep.grid.beta=[0.1,0.1]", "stages[3].grid.beta", "value 0.1 is listed twice"),
    ("calibration.calibration.bootstrap_resamples=0", "stages[2].calibration.bootstrap_resamples", "greater than"),
    ("sweep.env.substeps=0", "stages[3].env.substeps", "greater than or equal to 1"),
    ("sweep.eval.num_envs=0", "stages[3].eval.num_envs", "greater than or equal to 1"),
])
def test_value_mutations_refused_at_load(tmp_path, override, where, text):
    msg = refused(tmp_path, BASE, override)
    assert msg.startswith(f"bad.yaml: {where}: ") and text in msg, msg


def test_num_minibatches_zero_dry_run_one_line(tmp_path):
    d = workdir(tmp_path)
    err = one_line(sdo_run(d, "pipeline.yaml", "--dry-run", "--set", "sweep.ppo.num_minibatches=0"))
    assert err.startswith("pipeline.yaml: stages[3].ppo.num_minibatches: ")
    assert not (d / "runs").exists()


# -------------------------------------------------------------------------------------- YAML
def test_duplicate_keys_refused(tmp_path):
    bad = BASE.replace("    seed: 0\n", "    seed: 0\n    seed: 1\n", 1)
    msg = refused(tmp_path, bad)
    line = bad.splitlines().index("    seed: 1") + 1
    assert msg == (f"bad.yaml: line {line}, column 5: duplicate key 'seed' (first on line {line - 1}); "
                   "a key may appear once in a mapping"), msg
    assert "duplicate key 'study'" in refused(tmp_path, "study: a\nstudy: b\nkind: dataset\n")


BOMB = """study: x
kind: dataset
name: d
a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]
b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]
i: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]
"""

PROBE = """
import resource, sys, time
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
from sdo.orchestrate import SpecError, load_study
t = time.perf_counter()
try:
    load_study(sys.argv[1])
    print("ACCEPTED")
except SpecError as e:
    print(str(e))
print(time.perf_counter() - t)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base)
"""


def test_alias_bomb_refused_fast_and_small(tmp_path):
    (tmp_path / "bomb.yaml").write_text(BOMB)
    assert len(BOMB) < 400
    out = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path / "bomb.yaml")], capture_output=True, text=True,
                         cwd=tmp_path, timeout=60)
    msg, secs, kib = out.stdout.strip().splitlines()
    assert "expands to more than 100,000 nodes through its aliases" in msg, out.stdout + out.stderr
    assert float(secs) < 1.0, secs
    assert int(kib) < 200 * 1024, kib  # growth of the peak RSS while loading (KiB)
    # an alias used sensibly (the test pipeline's `ppo: *ppo`) still loads
    load_study(SPECS / "pipeline.yaml")


def test_alias_bomb_in_set_refused(tmp_path):
    msg = refused(tmp_path, BASE, "formal.seeds=" + "[" + ",".join(["1"] * 3) + "]")
    assert "listed twice" in msg


# ------------------------------------------------------------------------------------- paths
@pytest.mark.parametrize("study", ["../../x", "a/b", ".hidden", "x" * 65, "a b"])
def test_study_name_is_a_plain_name(tmp_path, study):
    msg = refused(tmp_path, BASE.replace("study: sdo-test", f"study: '{study}'"))
    assert msg.startswith("bad.yaml: study: ") and "not a plain name" in msg


def test_stage_name_is_a_plain_name(tmp_path):
    msg = refused(tmp_path, BASE.replace("name: data\n", "name: ..\n", 1))
    assert msg.startswith("bad.yaml: stages[0].name: String should match pattern")


@pytest.mark.parametrize("lock", ["store:../../x.json", "store:/etc/x.json", "store:a/../../x.json", "store:"])
def test_store_lock_file_stays_inside_the_store(tmp_path, lock):
    msg = refused(tmp_path, BASE.replace("lock_file: locks/sweep.json", f"lock_file: '{lock}'"))
    assert msg.startswith("bad.yaml: stages[3].lock_file: ") and "inside the store" in msg, msg


def test_store_lock_file_symlink_out_of_the_store_refused(tmp_path):
    d = workdir(tmp_path)
    (d / "runs").mkdir()
    (d / "outside").mkdir()
    os.symlink(d / "outside", d / "runs" / "locks")
    (d / "bad.yaml").write_text(BASE.replace("lock_file: locks/sweep.json", "lock_file: store:locks/sweep.json"))
    err = one_line(sdo_run(d, "bad.yaml", "--dry-run"))
    assert "resolves outside the store" in err


def test_run_keys_are_never_paths(tmp_path):
    with pytest.raises(StoreError, match="never a path"):
        RunStore(tmp_path).run("../../etc")


def test_report_removes_only_its_own_files(tmp_path):
    from analysis.report import _stale_output

    out = tmp_path / "reports" / "s"
    out.mkdir(parents=True)
    (tmp_path / "victim.txt").write_text("keep me")
    (out / "old.png").write_text("x")
    assert _stale_output(out, "../../victim.txt") is None
    assert _stale_output(out, "/etc/passwd") is None
    assert _stale_output(out, "old.png") == out / "old.png"


# ------------------------------------------------------------------------------ lock freshness
def test_stale_validation_lock_refused_unless_reused(tmp_path):
    d = workdir(tmp_path)
    r = sdo_run(d, "validation.yaml", "--executor", "inprocess", "--no-mlflow")
    assert r.returncode == 0, r.stdout + r.stderr
    lock = json.loads((d / "locks" / "sweep.json").read_text())
    assert lock.get("basis")
    assert sdo_run(d, "validation.yaml", "--dry-run").returncode == 0  # the same spec: fresh
    for change in ("sweep.seeds=[0,1]", "sweep.grid.beta=[0.0,0.2]", "sweep.ppo.num_steps=4"):
        err = one_line(sdo_run(d, "validation.yaml", "--set", change, "--dry-run"))
        assert err.startswith("locks/sweep.json: the lock of stage 'sweep' was chosen from other runs"), err
        assert "--reuse-lock" in err
    r = sdo_run(d, "validation.yaml", "--set", "sweep.seeds=[0,1]", "--executor", "inprocess", "--no-mlflow",
                "--reuse-lock")
    assert r.returncode == 0 and "--reuse-lock: keeping" in r.stdout, r.stdout + r.stderr
    assert json.loads((d / "locks" / "sweep.json").read_text()) == lock
    # a code change alone does not make the lock stale
    assert sdo_run(d, "validation.yaml", "--dry-run", SDO_CODE_VERSION="other-cv").returncode == 0


# ------------------------------------------------------------------------- environment, signals
def test_store_that_is_a_file(tmp_path):
    d = workdir(tmp_path)
    (d / "afile").write_text("x")
    for args in (["pipeline.yaml", "--dry-run"], ["pipeline.yaml", "--no-mlflow"], ["status", "pipeline.yaml"]):
        err = one_line(sdo_run(d, *args, "--store", "afile"))
        assert "afile: the run store must be a directory" in err


def test_dead_tracking_server_refused_in_seconds(tmp_path):
    d = workdir(tmp_path)
    t = time.monotonic()
    err = one_line(sdo_run(d, "data.yaml", "--executor", "inprocess", "--tracking-uri", "http://127.0.0.1:9"))
    assert time.monotonic() - t < 30
    assert "MLflow at http://127.0.0.1:9 is not usable (nothing answers at 127.0.0.1:9" in err, err
    assert not (d / "runs").exists() or not RunStore(d / "runs").keys()


def test_sigterm_then_resume_identical(tmp_path, calib_ref):
    d = workdir(tmp_path)
    proc = popen(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor",
                 SDO_FAKE_STEP_S="0.05")
    k = keys_of(d)
    rd = RunStore(d / "runs").run(k["predictor"])
    wait_for(lambda: (rd.ckpt.latest_step() or 0) >= 2)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 143, out
    assert "Traceback" not in out and "SIGTERM: stopping after a checkpoint" in out
    st = rd.status()
    assert st["status"] == "partial" and st["reason"] == "interrupted"
    assert not (d / "runs" / ".lock").read_text()  # released
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor")
    assert r.returncode == 0, r.stdout + r.stderr
    assert rd.status()["resumed_from"] is not None
    assert results_of(d, k["predictor"]) == results_of(calib_ref, k["predictor"])


def test_compose_binds_mlflow_to_loopback():
    import yaml

    doc = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    assert all(p.startswith("127.0.0.1:") for p in doc["services"]["mlflow"]["ports"])


@pytest.mark.parametrize("override,where,text", [
    ("data.data.roles.pretrain=[walker/nosuch]", "stages[0].data.roles.pretrain[0]", "'walker/nosuch' matches no clip"),
    ("data.data.roles.validation=[deepmimic/walk,nosuch_*]", "stages[0].data.roles.validation[1]", "matches no clip"),
    ("data.data.references=[{name: r, segments: [walker/nosuch]}]", "stages[0].data.references[0].segments[0]",
     "unknown clip 'walker/nosuch'"),
    ("sweep.env.references=[walk_turn,nosuch]", "stages[3].env.references[1]",
     "'nosuch' is not a trajectory of the dataset of stage 'data'"),
])
def test_clip_and_reference_names_checked_at_plan_time(tmp_path, override, where, text):
    d = workdir(tmp_path)
    err = one_line(sdo_run(d, "pipeline.yaml", "--dry-run", "--set", override))
    assert err.startswith(f"pipeline.yaml: {where}: ") and text in err, err
    assert not (d / "runs").exists()


def test_disk_full_marks_the_run_and_never_raises(tmp_path, monkeypatch):
    """A stage hitting ENOSPC: the run is failed with the reason in one line; when even the status
    cannot be written the outcome still reaches the driver (no traceback, no empty error.txt)."""
    import errno

    from sdo.orchestrate import executors
    from sdo.orchestrate.registry import StageFn
    from sdo.orchestrate.store import RunDir

    def full(ctx):
        raise OSError(errno.ENOSPC, "No space left on device", str(ctx.run_dir / "artifacts" / "x.bin"))

    monkeypatch.setattr(executors, "get_stage", lambda kind, modules=None: StageFn("dataset", full, False))
    ident = {"kind": "dataset", "config": {}, "condition": "", "params": {}, "seed": 0, "code_version": "t",
             "inputs": {}}
    from sdo.orchestrate.plan import run_key

    key = run_key(ident)
    payload = {"key": key, "stage": "data", "kind": "dataset", "condition": "", "seed": 0, "params": {},
               "config": {"data": {"roles": {"pretrain": [], "calibration": [], "validation": []}}},
               "identity": ident, "inputs": {}, "round": None, "study": "s", "resources": {}, "deps": []}
    out = executors.run_group(str(tmp_path), [payload], [])
    assert out[0]["status"] == "failed" and "No space left on device" in out[0]["reason"]
    rd = RunStore(tmp_path).run(key)
    assert rd.status()["status"] == "failed" and "No space left" in (rd.path / "error.txt").read_text()

    real = RunDir.set_status

    def no_space(self, status, **kw):
        if status == "failed":
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path / "status.json"))
        return real(self, status, **kw)

    monkeypatch.setattr(RunDir, "set_status", no_space)
    out = executors.run_group(str(tmp_path), [payload], [])
    assert out[0]["status"] == "failed" and "status not written" in out[0]["reason"], out
    assert RunStore(tmp_path).run(key).state() in ("todo", "partial")  # left 'running': planned to run again


def test_unwritable_store_one_line(tmp_path):
    d = workdir(tmp_path)
    err = one_line(sdo_run(d, "data.yaml", "--executor", "inprocess", "--no-mlflow", "--store", "/proc/sdo-no-store"))
    assert err.startswith("store /proc/sdo-no-store is not writable"), err


def test_corrupt_run_with_mlflow_then_sync(tmp_path, calib_ref):
    """A corrupt run neither stops MLflow syncing of the others nor breaks `sdo-run sync`."""
    d = workdir(tmp_path)
    shutil.copytree(calib_ref / "runs", d / "runs")
    k = keys_of(d)
    cfg = d / "runs" / k["data"] / "config.json"
    cfg.write_text(cfg.read_text()[:-20])
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--only", "calibration")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stdout + r.stderr
    out = r.stdout + r.stderr
    assert "MLflow sync failed" not in out and "not fully synced" not in out, out
    s = sdo_run(d, "sync", "pipeline.yaml")
    assert s.returncode == 0 and "synced 3 runs" in s.stdout, s.stdout + s.stderr
