"""Eqs. 4 and 9-14 against hand-computed values, for numpy and JAX inputs."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from sdo import energy as E


def test_latent_deviation_eq9_hand_values():
    z = np.array([[1.0, 2.0], [0.0, 0.0]])
    mu = np.array([0.0, 1.0])
    sigma = np.array([1.0, 0.5])
    # row 0: ((1-0)/(1+1e-6))^2 and ((2-1)/(0.5+1e-6))^2 -> mean
    r0 = 0.5 * ((1 / (1 + 1e-6)) ** 2 + (1 / (0.5 + 1e-6)) ** 2)
    r1 = 0.5 * ((0.0 / (1 + 1e-6)) ** 2 + (-1 / (0.5 + 1e-6)) ** 2)
    out = E.latent_deviation(z, mu, sigma)
    assert isinstance(out, np.ndarray) and out.shape == (2,)
    np.testing.assert_allclose(out, [r0, r1], rtol=1e-12)
    outj = E.latent_deviation(jnp.asarray(z), mu, sigma)
    assert not isinstance(outj, np.ndarray)
    np.testing.assert_allclose(np.asarray(outj), [r0, r1], rtol=1e-6)
    with pytest.raises(ValueError, match="d_z"):
        E.latent_deviation(z, mu[:1], sigma[:1])


def test_robust_scale_eq10_hand_values():
    # q50=1, q95=3: (e-1)/(2+1e-6), clipped to [0, 3]
    e = np.array([0.0, 1.0, 2.0, 3.0, 100.0])
    out = E.robust_scale(e, 1.0, 3.0)
    d = 2.0 + 1e-6
    np.testing.assert_allclose(out, [0.0, 0.0, 1 / d, 2 / d, 3.0], rtol=1e-12)
    np.testing.assert_allclose(E.robust_scale(e, 1.0, 3.0, clip=1.5)[-1], 1.5)
    np.testing.assert_allclose(np.asarray(E.robust_scale(jnp.asarray(e), 1.0, 3.0)), out, rtol=1e-6)


def test_refinement_deviation_eq12_hand_values():
    coarse = np.zeros((2, 3, 2))
    refined = np.zeros((2, 3, 2))
    refined[0, 0, 0] = 2.0  # ||.||^2 = 4 over M*D = 6
    refined[1] = 1.0  # 6 / 6
    out = E.refinement_deviation(refined, coarse)
    np.testing.assert_allclose(out, [4 / 6, 1.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(E.refinement_deviation(jnp.asarray(refined), coarse)), out, rtol=1e-6)
    with pytest.raises(ValueError, match="refined"):
        E.refinement_deviation(refined, coarse[:, :2])


def test_joint_energy_and_reliability_eq4_eq14():
    np.testing.assert_allclose(E.joint_energy(0.5, 0.25, 2.0), 1.0)
    c = E.reliability(np.array([0.0, 0.5, 3.0]), np.array([0.0, 0.25, 3.0]), 2.0, 1.0)
    np.testing.assert_allclose(c, [1.0, math.exp(-1.0), math.exp(-9.0)], rtol=1e-12)
    # product form of Eq. 14 with tau = 0.5
    c2 = E.reliability(0.3, 0.2, 2.0, 0.5)
    np.testing.assert_allclose(c2, math.exp(-0.3 / 0.5) * math.exp(-2.0 * 0.2 / 0.5), rtol=1e-12)
    cj = E.reliability(jnp.asarray([0.5]), jnp.asarray([0.25]), 2.0, 1.0)
    np.testing.assert_allclose(np.asarray(cj), [math.exp(-1.0)], rtol=1e-6)
    with pytest.raises(ValueError, match="tau_energy"):
        E.reliability(0.1, 0.1, 2.0, 0.0)
