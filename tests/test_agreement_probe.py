"""benchmarks/agreement_probe.py: its split of d_state into Eqs. 15-17's parts and its summary."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import agreement_probe as probe  # noqa: E402

from sdo import reward as R  # noqa: E402


@pytest.mark.parametrize("w", [(1.0, 1.0, 1.0), (2.0, 0.5, 3.0), (0.0, 1.0, 0.0)])
def test_parts_add_up_to_eq18(w):
    rng = np.random.default_rng(0)
    nq, nv, B = 14, 13, 6
    q, q_hat = rng.normal(size=(B, nq)), rng.normal(size=(B, nq))
    qd, qd_hat = rng.normal(size=(B, nv)), rng.normal(size=(B, nv))
    s_q, s_qd = rng.uniform(0.1, 1.0, nq), rng.uniform(0.5, 2.0, nv)
    pos_idx = np.r_[0:3, 7:nq]
    quat_idx = np.array([[3, 4, 5, 6]])
    parts = probe._parts(R, q, qd, q_hat, qd_hat, s_q, s_qd, pos_idx, quat_idx, w)
    whole = R.state_distance(q, qd, q_hat, qd_hat, s_q, s_qd, pos_idx, quat_idx, w)
    np.testing.assert_allclose(sum(parts), whole, rtol=1e-12)
    # each part is its own channel: the velocity part moves with qd alone
    parts2 = probe._parts(R, q, qd + 1.0, q_hat, qd_hat, s_q, s_qd, pos_idx, quat_idx, w)
    np.testing.assert_allclose(parts2[0], parts[0])
    np.testing.assert_allclose(parts2[2], parts[2])
    assert w[1] == 0.0 or not np.allclose(parts2[1], parts[1])


def test_summary():
    d_pos, d_vel, d_rot = np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 5.0]), np.array([0.5, 0.5, 0.5])
    d = d_pos + d_vel + d_rot
    row = probe.summarize("x", d_pos, d_vel, d_rot, np.exp(-d / 0.5), [0.5, 4.0], 0.5)
    assert row["median_d_state"] == pytest.approx(3.5)
    assert math.exp(-row["median_d_state"] / row["tau_for_median_agreement_half"]) == pytest.approx(0.5)
    assert row["mean_agreement"]["4.0"] == pytest.approx(np.mean(np.exp(-d / 4.0)))
    assert sum(row["share_of_d"].values()) == pytest.approx(1.0)
    assert row["max_abs_diff_to_env_agreement"] == pytest.approx(0.0, abs=1e-15)
    # an env that reports another agreement shows up in the check
    bad = probe.summarize("x", d_pos, d_vel, d_rot, np.exp(-d / 0.5) + 0.1, [0.5], 0.5)
    assert bad["max_abs_diff_to_env_agreement"] == pytest.approx(0.1)


def test_velocity_shares_name_the_noisy_joints():
    vel = np.zeros((4, 3))
    vel[:, 1] = 3.0
    vel[:, 2] = 1.0
    row = probe.summarize("x", np.zeros(4), vel.mean(axis=1), np.zeros(4), None, [0.5], 0.5, vel_dof=vel,
                          dof_names=["root_0", "neck_x", "elbow"], top=2)
    assert row["d_vel_share_by_velocity"] == {"neck_x": pytest.approx(0.75), "elbow": pytest.approx(0.25)}


@pytest.mark.parametrize("flag,value", [("--scale-floor-qd", v) for v in ("-1", "nan", "inf")]
                         + [("--checkpoint-std", v) for v in ("0.05,x", "0", "-0.1", "nan", "0.05,inf")])
def test_bad_option_values_are_refused(tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as e:
        probe.main(["--calibration", str(tmp_path), flag, value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1


def test_task_alignment_fields():
    # three envs: env 0 tracks well (small d, high mimic), env 2 badly; env 1 has no kept step
    d_pos = np.array([0.1, 0.2, 3.0, 4.0, 5.0])
    mimic = np.array([0.9, 0.8, 0.3, 0.2, 0.1])
    gate = np.array([1.0, 0.5, 1.0, 1.0, 0.0])
    env_id = np.array([0, 0, 2, 2, 2])
    z = np.zeros(5)
    row = probe.summarize("x", d_pos, z, z, None, [1.0, 8.0], 1.0, mimic=mimic, gate=gate, env_id=env_id,
                          n_envs=3)
    assert row["spearman_d_state_vs_mimic"] == pytest.approx(-1.0)
    assert row["mean_mimic_reward"] == pytest.approx(mimic.mean())
    assert row["mean_gate_c"] == pytest.approx(gate.mean())
    assert row["per_env_steps_alive"] == pytest.approx(5 / 3)
    assert row["per_env_mimic_return"] == pytest.approx(mimic.sum() / 3)
    want = (gate * np.exp(-d_pos / 8.0)).sum() / 3
    assert row["per_env_gated_agreement_return"]["8.0"] == pytest.approx(want)
    # a distance that runs against the task shows up with the other sign
    flipped = probe.summarize("x", d_pos, z, z, None, [1.0], 1.0, mimic=mimic[::-1].copy())
    assert flipped["spearman_d_state_vs_mimic"] == pytest.approx(1.0)
    assert "per_env_mimic_return" not in flipped


def _run_with_policy(tmp_path, blob: bytes, sha: str | None):
    run = tmp_path / "run"
    (run / "artifacts").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "artifacts" / "policy.msgpack").write_bytes(blob)
    import hashlib
    import json

    man = {"policy.msgpack": {"sha256": sha if sha is not None else hashlib.sha256(blob).hexdigest()}}
    (run / "artifacts.json").write_text(json.dumps(man))
    return run


def test_policy_file_is_verified_against_its_manifest(tmp_path, capsys):
    run = _run_with_policy(tmp_path, b"policy bytes", None)
    assert probe._policy_file(run) == (run, b"policy bytes")
    # one changed byte: refused with one line naming the file, exit code 2
    (run / "artifacts" / "policy.msgpack").write_bytes(b"policy bytez")
    with pytest.raises(SystemExit) as e:
        probe._policy_file(run)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "policy.msgpack" in err and "sha256" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("missing", ["config.json", "artifacts.json", "artifacts/policy.msgpack"])
def test_policy_file_missing_parts_are_refused(tmp_path, capsys, missing):
    run = _run_with_policy(tmp_path, b"x", None)
    (run / missing).unlink()
    with pytest.raises(SystemExit) as e:
        probe._policy_file(run)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert missing.split("/")[-1] in err and len(err.strip().splitlines()) == 1


def test_policy_option_is_checked_before_any_rollout(tmp_path, capsys):
    cal = tmp_path / "cal"
    cal.mkdir()
    (cal / "config.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        probe.main(["--calibration", str(cal), "--policy", str(tmp_path / "nowhere")])
    assert e.value.code == 2
    assert "--policy" in capsys.readouterr().err
