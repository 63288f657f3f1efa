"""SDO energies and reliability gain: the paper's Eqs. 4 and 9-14 as pure functions.

Every function accepts numpy arrays (or Python floats) or JAX arrays and returns the same kind:
JAX inputs give JAX outputs (so the functions can live inside ``jit``), anything else goes through
numpy. This module imports neither jax nor flax at import time.

``EPS`` (1e-6) is the paper's epsilon wherever an equation writes one.
"""
from __future__ import annotations

import numpy as np

EPS = 1e-6


def _xp(*arrays):
    """The array namespace for ``arrays``: ``jax.numpy`` if any is a JAX array, else numpy."""
    for a in arrays:
        if type(a).__module__.startswith(("jax", "jaxlib")):
            import jax.numpy as jnp  # local: JAX only for JAX inputs

            return jnp
    return np


def latent_deviation(z, mu, sigma):
    """Raw latent deviation, Eq. 9: ``mean_j ((z_j - mu_j) / (sigma_j + eps))^2``.

    ``z`` is (..., d_z); ``mu`` and ``sigma`` are the calibration's per-dimension latent mean and
    standard deviation (d_z,). The mean runs over the last axis, so the result has shape ``z.shape[:-1]``.
    """
    xp = _xp(z, mu, sigma)
    z, mu, sigma = xp.asarray(z), xp.asarray(mu), xp.asarray(sigma)
    if z.shape[-1:] != mu.shape[-1:] or mu.shape != sigma.shape:
        raise ValueError(
            f"latent_deviation: z {z.shape}, mu {mu.shape}, sigma {sigma.shape} disagree on d_z"
        )
    return xp.mean(((z - mu) / (sigma + EPS)) ** 2, axis=-1)


def robust_scale(e, q50, q95, clip=3.0):
    """Robust calibration operator R, Eq. 10: ``clip((e - q50) / (q95 - q50 + eps), 0, clip)``.

    Used for Eq. 11 (``E_lat = R(e_lat_raw; q50_lat, q95_lat)``) and Eq. 13 (``E_ref``). The paper's
    upper clip is 3.0 (Table 4's "energy clip").
    """
    xp = _xp(e, q50, q95)
    e = xp.asarray(e)
    return xp.clip((e - q50) / (q95 - q50 + EPS), 0.0, clip)


def refinement_deviation(refined, coarse):
    """Raw refinement (dynamic-correction) deviation, Eq. 12: ``||X_hat - C||_F^2 / (M D)``.

    ``refined`` and ``coarse`` are (..., M, D) futures in normalised state space; the mean runs over
    the last two axes, so the result has shape ``refined.shape[:-2]``.
    """
    xp = _xp(refined, coarse)
    refined, coarse = xp.asarray(refined), xp.asarray(coarse)
    if refined.shape != coarse.shape or refined.ndim < 2:
        raise ValueError(
            f"refinement_deviation: refined {refined.shape} and coarse {coarse.shape} must be equal (..., M, D)"
        )
    return xp.mean((refined - coarse) ** 2, axis=(-2, -1))


def joint_energy(E_lat, E_ref, lambda_ref):
    """Joint SDO energy, Eq. 4: ``E_SDO = E_lat + lambda_ref * E_ref``."""
    xp = _xp(E_lat, E_ref, lambda_ref)
    return xp.asarray(E_lat) + lambda_ref * xp.asarray(E_ref)


def reliability(E_lat, E_ref, lambda_ref, tau_energy):
    """Reliability gain, Eq. 14: ``c = exp(-(E_lat + lambda_ref E_ref) / tau_energy)``, in (0, 1].

    Written as the product ``exp(-E_lat/tau) * exp(-lambda_ref E_ref/tau)`` of Eq. 14, which equals
    ``exp(-E_SDO/tau)`` with E_SDO from Eq. 4.
    """
    xp = _xp(E_lat, E_ref, lambda_ref, tau_energy)
    if not type(tau_energy).__module__.startswith(("jax", "jaxlib")) and np.any(np.asarray(tau_energy) <= 0):
        raise ValueError(f"reliability: tau_energy must be > 0, got {tau_energy}")
    return xp.exp(-joint_energy(E_lat, E_ref, lambda_ref) / tau_energy)
