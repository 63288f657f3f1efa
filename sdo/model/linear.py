"""The ridge forecast on normalised windows: the ``linear`` baseline of ``sdo.model.forecast`` and the
base of a predictor with ``PredictorConfig.residual_base = "linear"`` (issue 18).

On normalised windows ``H`` (B, N, D) and futures ``Y`` (B, M, D) the model is
``Y_hat = H[:, -1] + reshape([flatten(H), 1] @ W)``: a closed-form ridge regression of the future
residual ``Y - H[:, -1]`` on the flattened history and a bias (the bias is not penalised).

Why a predictor starts from it: on never-seen clips the ridge forecast on the three history frames
beats hold-last clearly at horizon 1 (0.026 vs 0.044 normalised MSE, GPU run of 2026-12-16), where the
one-step prior target is read, and a residual head that starts at zero from hold-last did not learn
that within its early-stopped budget. With the ridge forecast as the base, the predictor *is* the
ridge forecast at initialisation and its heads learn corrections to it.

The predictor's base (:func:`select_ridge`) chooses its penalty horizon by horizon on windows its fit
did not see: a small penalty wins at horizon 1 and a large one at horizon 30, where an unpenalised fit
on a few thousand windows overfits and loses to hold-last. The penalty shrinks either towards
hold-last (``W = 0``) or towards constant velocity (:func:`constant_velocity_weights`), a better
one-step forecast of the root and joint positions on smooth motion.
"""
from __future__ import annotations

import numpy as np

DEFAULT_ALPHA = 1.0


def _design(Hn: np.ndarray) -> np.ndarray:
    B = len(Hn)
    return np.concatenate([Hn.reshape(B, -1), np.ones((B, 1), Hn.dtype)], axis=1)


def fit_ridge_residual(Hn, Yn, alpha: float = DEFAULT_ALPHA, W0=None) -> np.ndarray:
    """Ridge weights ``W`` (N D + 1, M D), float64, of the residual ``Yn - Hn[:, -1]`` on ``[flatten(Hn), 1]``.

    Closed form ``W = (X^T X + alpha I')^{-1} (X^T R + alpha I' W0)`` (``I'`` without the bias entry):
    the penalty shrinks ``W`` towards ``W0`` (default 0, i.e. towards hold-last;
    :func:`constant_velocity_weights` shrinks towards constant velocity)."""
    Hn, Yn = np.asarray(Hn, np.float64), np.asarray(Yn, np.float64)
    if len(Hn) == 0:
        raise ValueError("fit_ridge_residual: no windows")
    if alpha < 0 or not np.isfinite(alpha):
        raise ValueError(f"fit_ridge_residual: alpha must be a finite number >= 0, got {alpha}")
    X = _design(Hn)
    R = (Yn - Hn[:, -1:, :]).reshape(len(Hn), -1)
    return _solve(X.T @ X, X.T @ R, alpha, W0)


def _solve(XtX, XtR, alpha: float, W0=None) -> np.ndarray:
    reg = alpha * np.eye(XtX.shape[0])
    reg[-1, -1] = 0.0
    rhs = XtR if W0 is None else XtR + reg @ W0
    return np.linalg.solve(XtX + reg, rhs)


def constant_velocity_weights(n_hist: int, n_fut: int, D: int, nq: int) -> np.ndarray:
    """``W`` of constant velocity in the ridge model's form: the first ``nq`` dimensions (qpos) move on
    at their last finite-difference rate, ``x_{t-1+h} = x_{t-1} + h (x_{t-1} - x_{t-2})``, the others
    (qvel) hold. Exact in normalised units too (normalisation is affine per dimension), and in the
    heading frame (one yaw turns every frame of a window); quaternions are not renormalised."""
    if n_hist < 2:
        raise ValueError("constant_velocity_weights: needs at least two history frames")
    W = np.zeros((n_hist * D + 1, n_fut * D))
    d = np.arange(nq)
    for m in range(n_fut):
        W[(n_hist - 1) * D + d, m * D + d] = m + 1
        W[(n_hist - 2) * D + d, m * D + d] = -(m + 1)
    return W


def select_ridge(H_fit, Y_fit, H_sel, Y_sel, alphas, nq: int | None = None, refit_on=None
                 ) -> tuple[np.ndarray, list[dict]]:
    """The ridge base, horizon by horizon: fitted on ``(H_fit, Y_fit)`` for every penalty in ``alphas``,
    shrunk towards hold-last and (with ``nq``) towards constant velocity; for each horizon the
    candidate with the lowest mean squared error on ``(H_sel, Y_sel)`` (windows the fit did not use)
    gives that horizon's columns of ``W``. With ``refit_on = (H, Y)`` the chosen candidates are fitted
    again on those windows (e.g. all the training windows: the choice stays, the weights see more data).
    Returns ``(W, choice)``, ``choice[m] = {"horizon", "towards", "alpha", "mse"}`` (``mse`` on the
    selection windows, before any refit)."""
    Hf, Yf = np.asarray(H_fit, np.float64), np.asarray(Y_fit, np.float64)
    Hs, Ys = np.asarray(H_sel, np.float64), np.asarray(Y_sel, np.float64)
    if len(Hf) == 0 or len(Hs) == 0:
        raise ValueError("select_ridge: needs fitting and selection windows")
    alphas = [float(a) for a in alphas]
    if not alphas or any(a < 0 or not np.isfinite(a) for a in alphas):
        raise ValueError(f"select_ridge: alphas must be finite numbers >= 0, got {alphas}")
    _, M, D = Yf.shape
    N = Hf.shape[1]
    X = _design(Hf)
    XtX, XtR = X.T @ X, X.T @ (Yf - Hf[:, -1:, :]).reshape(len(Hf), -1)
    Xs, Rs = _design(Hs), (Ys - Hs[:, -1:, :]).reshape(len(Hs), -1)
    towards = [("hold_last", None)]
    if nq is not None:
        towards.append(("constant_velocity", constant_velocity_weights(N, M, D, nq)))
    best_W = np.zeros_like(XtR)
    best_e = np.full(M, np.inf)
    choice: list[dict] = [{} for _ in range(M)]
    for name, W0 in towards:
        for a in alphas:
            W = _solve(XtX, XtR, a, W0)
            e = ((Rs - Xs @ W) ** 2).reshape(len(Hs), M, D).mean(axis=(0, 2))
            for m in np.flatnonzero(e < best_e):
                best_e[m] = e[m]
                best_W[:, m * D:(m + 1) * D] = W[:, m * D:(m + 1) * D]
                choice[m] = {"horizon": int(m + 1), "towards": name, "alpha": a, "mse": float(e[m])}
    if refit_on is not None:
        Ha, Ya = np.asarray(refit_on[0], np.float64), np.asarray(refit_on[1], np.float64)
        Xa = _design(Ha)
        XtX = Xa.T @ Xa
        XtR = Xa.T @ (Ya - Ha[:, -1:, :]).reshape(len(Ha), -1)
        W0s = dict(towards)
        for key in sorted({(c["towards"], c["alpha"]) for c in choice}):
            W = _solve(XtX, XtR, key[1], W0s[key[0]])
            for m, c in enumerate(choice):
                if (c["towards"], c["alpha"]) == key:
                    best_W[:, m * D:(m + 1) * D] = W[:, m * D:(m + 1) * D]
    return best_W, choice


def ridge_forecast(W, Hn, n_fut: int) -> np.ndarray:
    """Normalised future (B, M, D) of the ridge model ``W`` on normalised histories ``Hn`` (numpy)."""
    Hn = np.asarray(Hn, np.float64)
    B, _, D = Hn.shape
    return Hn[:, -1:, :] + (_design(Hn) @ np.asarray(W, np.float64)).reshape(B, n_fut, D)


def ridge_forecast_jnp(W, H, n_fut: int):
    """:func:`ridge_forecast` in JAX (traced inside the predictor), at full float32 matmul precision: a
    GPU's default (TF32) rounding would change the base the predictor's heads correct."""
    import jax  # noqa: PLC0415 (numpy callers of this module need no JAX)
    import jax.numpy as jnp  # noqa: PLC0415

    B, _, D = H.shape
    X = jnp.concatenate([H.reshape(B, -1), jnp.ones((B, 1), H.dtype)], axis=1)
    R = jnp.dot(X, W, precision=jax.lax.Precision.HIGHEST)
    return H[:, -1:, :] + R.reshape(B, n_fut, D)
