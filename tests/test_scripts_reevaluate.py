"""scripts/reevaluate.py on a tiny hand-made run store: a validation stage's policy re-evaluated.

The store holds what the stages write (a dataset file, the calibration run's ``prior_<ref>.npz`` named
by ``sdo.study.prior_filename``, a finished validation run with its config and policy); the reference
name has a collection prefix (``deepmimic/ramp``), so the prior file is ``prior_deepmimic__ramp.npz``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "scripts"))
from control_fixtures import SITES, ramp_qpos, tiny_layout, tiny_xml  # noqa: E402

import reevaluate  # noqa: E402
from sdo.config import EnvConfig, EvalConfig, MimicConfig, PPOConfig, SDOConfig  # noqa: E402
from sdo.control.env import ImitationEnv, kinematic_reference  # noqa: E402
from sdo.control.checkpoint import serialize_policy  # noqa: E402
from sdo.control.ppo import make_train  # noqa: E402
from sdo.data.dataset import Layout, MotionDataset, Trajectory  # noqa: E402
from sdo.prior.build import layout_fingerprint, save_prior  # noqa: E402
from sdo.prior.types import Prior  # noqa: E402
from sdo.study import prior_filename  # noqa: E402

REF = "deepmimic/ramp"
CV = "test-code-version"


def _store(tmp_path: Path) -> tuple[Path, Path]:
    import mujoco

    xml = tiny_xml(gravity=False, damping=20.0)
    m = mujoco.MjModel.from_xml_string(xml)
    lay0 = tiny_layout()
    layout = Layout(nq=11, nv=10, joint_names=lay0.joint_names, quat_blocks=lay0.quat_blocks, pos_idx=lay0.pos_idx,
                    body_names=tuple(m.body(i).name for i in range(m.nbody)), site_names=SITES)
    ref = kinematic_reference(m, ramp_qpos(120), 0.01, SITES)
    T = ref.qpos.shape[0]
    traj = Trajectory(REF, "deepmimic", ref.qpos, ref.qvel, np.zeros((T, m.nbody, 3)), np.tile([1.0, 0, 0, 0], (T, m.nbody, 1)),
                      ref.site_xpos, ref.site_xmat.reshape(T, len(SITES), 9), ref.site_cvel, loop=False, source_fps=100.0)
    ds = MotionDataset(xml, layout, {REF: traj}, roles={"validation": (REF,), "formal": (REF,)})
    store = tmp_path / "runs"
    dataset = tmp_path / "dataset.npz"
    ds.save(dataset)
    # the calibration run: the reference's prior (the reference itself as the target, all valid)
    cal = store / "cal0" / "artifacts"
    cal.mkdir(parents=True)
    save_prior(Prior(ref.qpos, ref.qvel, np.full(T, 0.3), np.full(T, 0.1), np.ones(T, bool), np.full(11, 0.2),
                     np.ones(10), meta={"layout_fingerprint": layout_fingerprint(layout), "layout": "tiny"}),
               cal / prior_filename(REF))
    # a finished validation run: its resolved config and an untrained policy
    env_cfg = EnvConfig(episode_steps=30, mimic=MimicConfig(sites=["upper_body", "right_foot", "left_foot", "head"]))
    ppo = PPOConfig(num_envs=4, num_steps=4, num_minibatches=1, hidden=[8], total_timesteps=16)
    ev = EvalConfig(num_envs=3, steps=40)
    env = ImitationEnv(env_cfg, xml, layout, [traj])
    runner = make_train(ppo, env).init(jax.random.PRNGKey(0), with_env=False)
    run = store / "val0"
    (run / "artifacts").mkdir(parents=True)
    (run / "artifacts" / "policy.msgpack").write_bytes(serialize_policy(runner.params["actor"], runner.obs_stats, ppo))
    config = {"ppo": ppo.model_dump(mode="json"), "env": env_cfg.model_dump(mode="json"),
              "eval": ev.model_dump(mode="json"), "sdo": SDOConfig(beta=0.05).model_dump(mode="json")}
    (run / "config.json").write_text(json.dumps({"stage": "validation", "kind": "validation", "condition": "sdo",
                                                 "seed": 0, "code_version": CV, "config": config,
                                                 "inputs": {"data": ["data0"], "calibration": ["cal0"]}}))
    (run / "status.json").write_text(json.dumps({"status": "done"}))
    (run / "results.json").write_text(json.dumps({"eval_return": 1.0, "eval_episode_length": 30.0}))
    return store, dataset


def test_reevaluates_a_validation_stage(tmp_path, monkeypatch):
    monkeypatch.setenv("SDO_CODE_VERSION", CV)
    store, dataset = _store(tmp_path)
    out = tmp_path / "out" / "reeval.json"
    res = reevaluate.main(["--store", str(store), "--dataset", str(dataset), "--stage", "validation",
                           "--envs", "3", "--steps", "40", "--check", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    (row,) = res["runs"]
    assert row["condition"] == "sdo" and row["key"] == "val0" and row["stored_eval_return"] == 1.0
    assert np.isfinite(row["eval_return"]) and row["eval_episodes"] > 0
    # with the stage's own evaluator settings (here the same envs and steps) the numbers are the same
    assert row["check_eval_return"] == row["eval_return"]
    assert res["paired"] is None  # one condition: nothing to pair


def test_missing_prior_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SDO_CODE_VERSION", CV)
    store, dataset = _store(tmp_path)
    (store / "cal0" / "artifacts" / prior_filename(REF)).unlink()
    with pytest.raises(SystemExit) as e:
        reevaluate.main(["--store", str(store), "--dataset", str(dataset), "--stage", "validation",
                         "--out", str(tmp_path / "o.json")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "prior_deepmimic__ramp.npz" in err, err
    assert not (tmp_path / "o.json").exists()


def _pinned_copy(tmp_path: Path) -> tuple[Path, str]:
    """A copy of this checkout's sdo/ with one extra file, so its code version differs from main's."""
    import shutil

    from sdo.orchestrate.plan import _code_version

    pin = tmp_path / "pin"
    shutil.copytree(ROOT / "sdo", pin / "sdo", ignore=shutil.ignore_patterns("__pycache__"))
    (pin / "sdo" / "pinned_marker.py").write_text("# a study's pinned code\n")
    return pin, _code_version(str(pin / "sdo"))


def _run_script(*args: str):
    import os
    import subprocess

    env = {k: v for k, v in os.environ.items() if k != "SDO_CODE_VERSION"}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "reevaluate.py"), *args],
                          capture_output=True, text=True, env=env, timeout=300)


def test_code_option_runs_a_pinned_sdo_folder_or_archive(tmp_path):
    """--code DIR and --code ARCHIVE import that sdo/, so the runs are matched on its code version."""
    import tarfile

    from sdo.orchestrate.plan import _code_version

    pin, cv = _pinned_copy(tmp_path)
    assert cv != _code_version(str(ROOT / "sdo"))
    archive = tmp_path / "sdo-pinned.tar.gz"
    with tarfile.open(archive, "w:gz") as tf:
        tf.add(pin / "sdo", arcname="sdo")
    store = tmp_path / "runs"
    store.mkdir()
    for code in (str(pin), str(archive)):
        r = _run_script("--store", str(store), "--stage", "formal", "--out", str(tmp_path / "o.json"),
                        "--code", code)
        assert r.returncode == 2, r.stderr
        # the error names the pinned copy's code version: the script ran that sdo/, not the checkout's
        assert f"code version {cv[:12]}" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "o.json").exists()


@pytest.mark.parametrize("what", ["missing", "no-sdo", "foreign-archive"])
def test_code_option_rejects_bad_input(tmp_path, what):
    import tarfile

    bad = tmp_path / what
    if what == "no-sdo":
        bad.mkdir()
    elif what == "foreign-archive":
        (tmp_path / "x.txt").write_text("x")
        bad = tmp_path / "foreign.tar.gz"
        with tarfile.open(bad, "w:gz") as tf:
            tf.add(tmp_path / "x.txt", arcname="x.txt")
    (tmp_path / "runs").mkdir()
    r = _run_script("--store", str(tmp_path / "runs"), "--out", str(tmp_path / "o.json"), "--code", str(bad))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --code:"), r.stderr


def test_backend_option_steps_another_physics(tmp_path, monkeypatch):
    """A run trained on Warp re-evaluated with --backend jax: the JAX physics' numbers, the same as for
    a run whose own backend is jax, and each row says which backend stepped it and which trained it."""
    monkeypatch.setenv("SDO_CODE_VERSION", CV)
    store, dataset = _store(tmp_path)
    args = ["--store", str(store), "--dataset", str(dataset), "--stage", "validation", "--envs", "3",
            "--steps", "40"]
    own = reevaluate.main(args + ["--out", str(tmp_path / "own.json")])
    cfg_p = store / "val0" / "config.json"
    cfg = json.loads(cfg_p.read_text())
    cfg["config"]["env"]["backend"] = "warp"
    cfg_p.write_text(json.dumps(cfg))
    other = reevaluate.main(args + ["--backend", "jax", "--out", str(tmp_path / "jax.json")])
    (a,), (b,) = own["runs"], other["runs"]
    assert (a["backend"], a["trained_backend"]) == ("jax", "jax")
    assert (b["backend"], b["trained_backend"]) == ("jax", "warp")
    assert b["eval_return"] == a["eval_return"] and b["eval_episode_length"] == a["eval_episode_length"]
    assert other["backend"] == "jax" and own["backend"] == "each run's own"
