"""Eqs. 14-22 against hand-computed values (numpy and jax paths)."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from sdo import reward as R

# nq = 9: root pos (3), root quat (4), 2 hinges; nv = 8
POS_IDX = np.array([0, 1, 2, 7, 8])
QUAT_IDX = np.array([[3, 4, 5, 6]])


def _state():
    q_hat = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2])
    qd_hat = np.zeros(8)
    # rotate the sim quaternion 0.5 rad about z, and flip its sign (sign invariance)
    half = 0.25
    q_sim = q_hat.copy()
    q_sim[3:7] = -np.array([math.cos(half), 0.0, 0.0, math.sin(half)]) * 3.0  # un-normalised
    q_sim[0] += 0.2  # x error
    q_sim[8] += 0.1  # hinge error
    qd_sim = qd_hat.copy()
    qd_sim[0] = 1.0
    qd_sim[7] = -2.0
    s_q = np.full(9, 0.5)
    s_qd = np.full(8, 2.0)
    return q_sim, qd_sim, q_hat, qd_hat, s_q, s_qd


def _hand():
    e = R.EPS
    d_pos = ((0.2 / (0.5 + e)) ** 2 + (0.1 / (0.5 + e)) ** 2) / 5  # Eq. 15
    d_vel = ((1.0 / (2.0 + e)) ** 2 + (2.0 / (2.0 + e)) ** 2) / 8  # Eq. 16
    d_rot = 0.5  # Eq. 17: 2*arccos(cos(0.25))
    return d_pos, d_vel, d_rot


@pytest.mark.parametrize("lib", ["numpy", "jax"])
def test_state_distance_hand_computed(lib):
    arrs = _state()
    if lib == "jax":
        arrs = tuple(jnp.asarray(a) for a in arrs)
    d_pos, d_vel, d_rot = _hand()
    tol = 1e-12 if lib == "numpy" else 1e-5
    d = R.state_distance(*arrs, POS_IDX, QUAT_IDX)
    assert abs(float(d) - (d_pos + d_vel + d_rot)) < tol * 10
    d_w = R.state_distance(*arrs, POS_IDX, QUAT_IDX, w=(2.0, 0.0, 3.0))  # Eq. 18 weights
    assert abs(float(d_w) - (2 * d_pos + 3 * d_rot)) < tol * 10
    if lib == "numpy":
        assert isinstance(d, np.floating | np.ndarray)
    else:
        assert hasattr(d, "devices")


def test_state_distance_batched_and_zero():
    q_sim, qd_sim, q_hat, qd_hat, s_q, s_qd = _state()
    qs = np.stack([q_sim, q_hat])
    qds = np.stack([qd_sim, qd_hat])
    d = R.state_distance(qs, qds, q_hat, qd_hat, s_q, s_qd, POS_IDX, QUAT_IDX)
    assert d.shape == (2,)
    assert d[1] == 0.0  # identical states: exactly zero (|<u,u>| clipped to 1)
    d_pos, d_vel, d_rot = _hand()
    np.testing.assert_allclose(d[0], d_pos + d_vel + d_rot, rtol=1e-12)


def test_quaternion_angle_clip_no_nan():
    q = np.array([0.0, 0, 1, 1, 1e-9, 0, 0, 0, 0])
    q2 = q.copy()
    q2[3:7] = q[3:7] * (1 + 1e-15)
    d = R.state_distance(q, np.zeros(8), q2, np.zeros(8), np.ones(9), np.ones(8), POS_IDX, QUAT_IDX)
    assert np.isfinite(d) and d >= 0


def test_state_distance_shape_error():
    q_sim, qd_sim, q_hat, qd_hat, s_q, s_qd = _state()
    with pytest.raises(ValueError, match="s_q"):
        R.state_distance(q_sim, qd_sim, q_hat, qd_hat, s_q[:5], s_qd, POS_IDX, QUAT_IDX)


def test_agreement_eq19():
    assert R.agreement(np.float64(0.0), 0.5) == 1.0
    np.testing.assert_allclose(R.agreement(np.array([1.0, 2.0]), 0.5), np.exp([-2.0, -4.0]))


def test_sdo_bonus_eq20_21_22():
    d = np.array([0.0, 0.5, 1.0, np.nan])
    c = np.array([1.0, 0.5, 0.25, 0.3])
    valid = np.array([True, True, True, False])
    b = R.sdo_bonus(c, d, 0.05, 0.5, valid)
    np.testing.assert_allclose(b[:3], 0.05 * c[:3] * np.exp(-d[:3] / 0.5), rtol=1e-12)
    assert b[3] == 0.0  # invalid entry exactly zero even with a NaN distance
    assert np.all((b >= 0) & (b <= 0.05))  # Eq. 21
    ungated = R.sdo_bonus(1.0, d[:3], 0.05, 0.5, valid[:3])  # Eq. 22
    np.testing.assert_allclose(ungated, 0.05 * np.exp(-d[:3] / 0.5), rtol=1e-12)
    zero = R.sdo_bonus(c, d, 0.0, 0.5, np.ones(4, bool))
    assert np.all(zero == 0.0) and not np.any(np.signbit(zero))
    # jax path, with NaN in c too
    bj = R.sdo_bonus(jnp.asarray([np.nan, 1.0]), jnp.asarray([np.nan, 0.0]), jnp.float32(0.0), 0.5, jnp.ones(2, bool))
    assert np.all(np.asarray(bj) == 0.0)


def test_reliability_eq14():
    E_lat = np.array([0.0, 1.0, 0.5])
    E_ref = np.array([0.0, 0.5, 1.0])
    c = R.reliability(E_lat, E_ref, 2.0, 1.0)
    np.testing.assert_allclose(c, np.exp(-(E_lat + 2.0 * E_ref)), rtol=1e-12)
    assert c[0] == 1.0


def test_total_reward_eq6():
    assert R.total_reward(1.25, 0.0) == 1.25
