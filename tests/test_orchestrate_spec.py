"""Spec validation (exact one-line messages, nothing written), --set, and run-key stability."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sdo.orchestrate import RunStore, SpecError, load_study, make_plan

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "experiments" / "_test"
PY = sys.executable


@pytest.fixture()
def work(tmp_path, monkeypatch):
    for f in SPECS.glob("*.yaml"):
        shutil.copy(f, tmp_path / f.name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def cli(*args, cwd):
    env = {**os.environ, "SDO_CODE_VERSION": "test"}
    return subprocess.run([PY, "-m", "sdo.orchestrate.cli", *args], cwd=cwd, capture_output=True, text=True, env=env)


def refused(work, text, *args):
    (work / "bad.yaml").write_text(text)
    with pytest.raises(SpecError) as e:
        load_study("bad.yaml", list(args))
    return str(e.value)


BASE = (SPECS / "pipeline.yaml").read_text()


def test_unknown_key(work):
    bad = BASE.replace("    seeds: [0, 1]\n    resources: {group_size: 2}", "    seeds: [0, 1]\n    colour: red\n    resources: {group_size: 2}")
    assert refused(work, bad) == "bad.yaml: stages[5].colour: Extra inputs are not permitted"
    bad = BASE.replace("checkpoint_every: 2}", "checkpoint_every: 2, bogus: 1}")
    assert refused(work, bad) == "bad.yaml: stages[1].train.bogus: Extra inputs are not permitted"


def test_wrong_type_and_model_rule(work):
    bad = BASE.replace("num_envs: 4,", "num_envs: four,")
    assert refused(work, bad) == "bad.yaml: stages[3].ppo.num_envs: Input should be a valid integer"
    bad = BASE.replace("num_minibatches: 2,", "num_minibatches: 3,")
    assert refused(work, bad) == ("bad.yaml: stages[3].ppo: num_envs*num_steps=8 is not divisible by "
                                  "num_minibatches=3")
    bad = BASE.replace("kind: pretrain", "kind: pretrian")
    assert refused(work, bad).startswith("bad.yaml: stages[1].kind: Input should be 'dataset', 'pretrain'")


def test_inputs(work):
    assert refused(work, BASE.replace("inputs: {data: data, predictor: predictor}", "inputs: {data: data}")) == (
        "bad.yaml: stages[2].inputs: missing input 'predictor' (a calibration stage needs: data, predictor)")
    assert refused(work, BASE.replace("inputs: {data: data}", "inputs: {data: dta}")) == (
        "bad.yaml: stages[1].inputs.data: unknown stage 'dta'")
    assert refused(work, BASE.replace("inputs: {data: data}", "inputs: {data: nowhere.yaml}")) == (
        "bad.yaml: stages[1].inputs.data: file not found: nowhere.yaml")
    assert refused(work, BASE.replace("inputs: {data: data}", "inputs: {data: 'artifact:x.npz'}")) == (
        "bad.yaml: stages[1].inputs.data: artifact not found: x.npz")
    assert refused(work, BASE.replace("inputs: {data: data, predictor: predictor}", "inputs: {data: predictor, predictor: predictor}")) == (
        "bad.yaml: stages[2].inputs.data: stage 'predictor' is a pretrain stage; expected dataset")


def test_cycles(work):
    bad = BASE.replace("inputs: {data: data}\n", "inputs: {data: data, extra: calibration}\n")
    assert refused(work, bad) == ("bad.yaml: stages[1].inputs.extra: cycle of stages: "
                                  "predictor -> calibration -> predictor")
    (work / "a.yaml").write_text("study: s\nkind: pretrain\nname: a\ninputs: {data: b.yaml}\n")
    (work / "b.yaml").write_text("study: s\nkind: dataset\nname: b\ninputs: {x: a.yaml}\n"
                                 "data: {roles: {pretrain: [], calibration: [], validation: []}}\n")
    with pytest.raises(SpecError) as e:
        load_study("a.yaml")
    assert str(e.value) == "b.yaml: inputs: cycle of spec files: a.yaml -> b.yaml -> a.yaml"


def test_yaml_errors(work):
    assert refused(work, "study: s\nstages:\n  - kind: dataset\n    name: [x\n") == (
        "bad.yaml: line 5, column 1: YAML syntax error: expected ',' or ']', but got '<stream end>'")
    assert refused(work, "study: s\nkind: !!python/object/apply:os.system ['echo hi']\n") == (
        "bad.yaml: line 2, column 7: object tags are not allowed, specs are data only: !!python/object/apply:os.system")
    assert refused(work, "stages: []\n") == "bad.yaml: study: Field required"
    assert refused(work, "- 1\n") == "bad.yaml: a spec must be a mapping with 'study' and 'kind' or 'stages'"
    assert refused(work, "study: s\nkind: dataset\nname: d\ndata: {roles: {pretrain: [], calibration: [], validation: []}}\nwhen: 2024-01-01\n") == (
        "bad.yaml: value of type date is not allowed (use numbers, strings, lists, mappings)")


def test_cli_refusal_writes_nothing(work):
    (work / "bad.yaml").write_text(BASE.replace("num_envs: 4,", "num_envs: 4.5,"))
    r = cli("bad.yaml", "--executor", "inprocess", cwd=work)
    assert r.returncode == 2
    assert r.stderr == "bad.yaml: stages[3].ppo.num_envs: Input should be a valid integer\n"
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert not (work / "runs").exists() and not (work / "mlflow.db").exists() and not (work / "mlruns").exists()
    r = cli("pipeline.yaml", "--dry-run", "--set", "sweep.ppo.num_envs=x", cwd=work)
    assert (r.returncode, r.stderr) == (2, "pipeline.yaml: stages[3].ppo.num_envs: Input should be a valid integer\n")
    r = cli("pipeline.yaml", "--dry-run", "--set", "nosuch.seed=1", cwd=work)
    assert (r.returncode, r.stderr) == (2, "pipeline.yaml: --set nosuch.seed=1: no stage or field 'nosuch'\n")
    assert not (work / "runs").exists()


def test_set_overrides(work):
    s = load_study("pipeline.yaml", ["formal.seeds=[0,1,2]", "stages[1].train.coarse_steps=7", "study=other"])
    assert s.name == "other"
    assert s.stages["formal"].model.seeds == [0, 1, 2]
    assert s.stages["predictor"].model.train.coarse_steps == 7
    s = load_study("formal.yaml", ["seeds=[3]", "predictor.seed=5"])  # top-level single stage + an included stage
    assert s.stages["formal"].model.seeds == [3] and s.stages["predictor"].model.seed == 5


def test_multi_file_study(work):
    s = load_study("formal.yaml")
    assert list(s.stages) == ["data", "predictor", "calibration", "sweep", "formal"]
    assert s.name == "sdo-test-multi"
    assert s.stages["sweep"].lock_path() == (work / "locks" / "sweep.json").resolve()


def keys(spec, *sets, cv="A"):
    plan = make_plan(load_study(spec, list(sets)), RunStore("runs"), code_version_override=cv)
    return {(r.stage, r.condition, json.dumps(r.params, sort_keys=True), r.seed, r.round): r.key for r in plan.runs}


def test_keys_stable_and_sensitive(work):
    k0 = keys("pipeline.yaml")
    # same across processes
    code = ("import json,sys; from sdo.orchestrate import *;"
            "p=make_plan(load_study('pipeline.yaml'),RunStore('runs'),code_version_override='A');"
            "print(json.dumps([r.key for r in p.runs]))")
    out = subprocess.run([PY, "-c", code], cwd=work, capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == [r.key for r in make_plan(load_study("pipeline.yaml"), RunStore("runs"),
                                                        code_version_override="A").runs]
    # explicit defaults = filled defaults
    assert keys("pipeline.yaml", "predictor.train.batch_size=256", "predictor.model.n_fut=30") == k0
    # a config value changes the run and everything downstream of it, not upstream
    k1 = keys("pipeline.yaml", "predictor.train.learning_rate=0.001")
    data_k = [k for k in k0 if k[0] == "data"][0]
    pre_k = [k for k in k0 if k[0] == "predictor"][0]
    cal_k = [k for k in k0 if k[0] == "calibration"][0]
    assert k1[data_k] == k0[data_k] and k1[pre_k] != k0[pre_k] and k1[cal_k] != k0[cal_k]
    # seed, code version
    k2 = keys("pipeline.yaml", "predictor.seed=1")
    assert k2[data_k] == k0[data_k] and k2[("predictor", "", "{}", 1, None)] != k0[pre_k]
    k2b = keys("pipeline.yaml", "formal.seeds=[0,7]", "sweep.seeds=[0,7]")
    assert k2b[("sweep", "sdo", json.dumps({"beta": 0.0, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5}, sort_keys=True), 0, 0)] \
        == k0[("sweep", "sdo", json.dumps({"beta": 0.0, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5}, sort_keys=True), 0, 0)]
    k3 = keys("pipeline.yaml", cv="B")
    assert all(k3[k] != v for k, v in k0.items() if v)
    # resources and names of other stages do not change results, so not keys
    assert keys("pipeline.yaml", "sweep.resources.group_size=1") == k0
    # a formal run's key is unknown until its lock exists; a lock file fixes it
    assert all(v is None for k, v in k0.items() if k[0] == "formal")
    (work / "locks").mkdir()
    (work / "locks" / "sweep.json").write_text(json.dumps(
        {"locked": {"beta": 0.05, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5}}))
    k4 = keys("pipeline.yaml")
    f4 = {k: v for k, v in k4.items() if k[0] == "formal"}
    assert len(f4) == 4 and all(f4.values()) and len(set(f4.values())) == 4
    (work / "locks" / "sweep.json").write_text(json.dumps(
        {"locked": {"beta": 0.1, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5}}))
    assert not set(f4.values()) & set(v for k, v in keys("pipeline.yaml").items() if k[0] == "formal")


def test_artifact_input_hash(work):
    (work / "clips.npz").write_bytes(b"one")
    spec = BASE.replace("inputs: {data: data}", "inputs: {data: data, extra: 'artifact:clips.npz'}")
    (work / "art.yaml").write_text(spec)
    a = keys("art.yaml")
    (work / "clips.npz").write_bytes(b"two")
    b = keys("art.yaml")
    pre = [k for k in a if k[0] == "predictor"][0]
    assert a[pre] != b[pre]


@pytest.mark.parametrize("spec", sorted(p.name for p in (REPO / "experiments").glob("*.yaml")))
def test_shipped_specs_load(spec, tmp_path, monkeypatch):
    """Every spec in experiments/ validates (no data file needed to load a spec)."""
    shutil.copytree(REPO / "experiments", tmp_path / "experiments")
    monkeypatch.chdir(tmp_path)
    study = load_study(f"experiments/{spec}")
    assert study.stages


def test_subset_of_seeds_and_group_keeps_run_keys(work):
    """Running part of a stage (fewer seeds/conditions, a smaller group: how a GPU call that cannot
    fit a whole stage runs it) plans the very runs of the whole stage, so the parts add up."""
    (work / "locks").mkdir(exist_ok=True)
    (work / "locks" / "sweep.json").write_text(json.dumps(
        {"locked": {"beta": 0.1, "lambda_ref": 1.0, "tau_energy": 1.0, "tau_distance": 2.0}}))
    full = make_plan(load_study("pipeline.yaml"), RunStore("runs"))
    part = make_plan(load_study("pipeline.yaml", ["formal.seeds=[0]", "formal.conditions=[sdo]",
                                                  "formal.resources.group_size=1"]), RunStore("runs"))
    fk = {(r.condition, r.seed): r.key for r in full.stages["formal"].runs}
    pk = {(r.condition, r.seed): r.key for r in part.stages["formal"].runs}
    assert len(pk) == 1 and len(fk) > 1 and None not in fk.values()
    for k, v in pk.items():
        assert fk[k] == v
