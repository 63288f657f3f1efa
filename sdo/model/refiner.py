"""Diffusion-inspired deterministic refiner ``g_phi(C, z)``, Sec. 3.4 and Eq. 8 (flax.linen).

Schedule. Cosine schedule (Nichol & Dhariwal) on ``S = refine_steps`` steps:
``alpha_bar(s) = f(s) / f(0)``, ``f(s) = cos^2(((s / S) + 0.008) / 1.008 * pi / 2)``, s = 0..S, with
``alpha_bar`` clipped to ``[1e-4, 1]`` so ``sqrt(alpha_bar)`` never vanishes at ``s = S``.

Network. At step ``s`` the refiner network ``v_phi`` sees, *per future frame* m, the concatenation
``[x_s[m] (D), z (latent_dim), temb(s) (time_dim), pos(m) (POS_DIM)]``: the current estimate of that
frame, the Transformer's latent code and the time embedding broadcast over frames (the paper's
concatenation of estimate, z and time embedding), plus a fixed sinusoidal code of the frame index m so
the shared per-frame MLP knows which horizon it corrects (our addition; per-frame rather than a
flattened 30*D vector keeps the first layer small and shares weights across horizons).
``temb(s) = Dense(time_dim)(GELU(Dense(time_dim)(sinusoidal(s))))``. The concatenation goes through
Dense(refine_hidden), ``refine_blocks`` residual blocks ``h += Dense(H)(GELU(Dense(H)(LN(h))))``, a
LayerNorm and a ``refine_hidden -> D`` projection, giving the v-like correction ``v`` (M, D).

Update (deterministic DDIM, no noise), for s = S, S-1, ..., 1 with ``a = alpha_bar(s)``,
``a' = alpha_bar(s-1)``:

    x_S     = C                                           (start from the coarse future)
    v       = v_phi(x_s, z, s)
    x0_hat  = sqrt(a) * x_s - sqrt(1 - a) * v             (v-parameterisation)
    eps_hat = sqrt(1 - a) * x_s + sqrt(a) * v
    x_{s-1} = sqrt(a') * x0_hat + sqrt(1 - a') * eps_hat

and the refined future is ``X_hat = x_0`` (``a'`` = alpha_bar(0) = 1 at the last step, so
``x_0 = x0_hat``). With ``v = 0`` each step maps ``x_s`` to ``cos(theta_s - theta_{s-1}) x_s``
(``alpha_bar = cos^2 theta``), so the loop returns a slightly shrunk copy of C (x 0.94 for S = 20):
``PredictorConfig.refine_zero_init`` (default on) zero-initialises ``v_phi``'s output layer so the
refiner *starts* from the coarse future and learns corrections to it, instead of starting from a
random re-prediction (with a random head the first step, at alpha_bar(S) ~ 1e-4, all but discards C). The loop is a ``jax.lax.scan`` with shared weights. Training (Eq. 8) backpropagates
``||X_hat - Y||_F^2 / (M D)`` through the unrolled loop, with the Transformer frozen.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from sdo.config import PredictorConfig
from sdo.model.transformer import check_config, sinusoidal, sinusoidal_of

POS_DIM = 32


def cosine_alpha_bar(steps: int) -> jnp.ndarray:
    """``alpha_bar(s)`` for s = 0..steps (length steps+1), cosine schedule, clipped to [1e-4, 1]."""
    s = jnp.arange(steps + 1, dtype=jnp.float32) / steps
    f = jnp.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    return jnp.clip(f / f[0], 1e-4, 1.0)


class RefineNet(nn.Module):
    """``v_phi``: (x_s (B, M, D), z (B, L), s scalar) -> v (B, M, D)."""

    cfg: PredictorConfig
    state_dim: int

    @nn.compact
    def __call__(self, x, z, s):
        c = self.cfg
        B, M, _ = x.shape
        t = sinusoidal_of(jnp.asarray(s, jnp.float32)[None], c.time_dim)
        t = nn.Dense(c.time_dim, name="time_out")(nn.gelu(nn.Dense(c.time_dim, name="time_hidden")(t)))  # (1, time_dim)
        feats = jnp.concatenate(
            [
                x,
                jnp.broadcast_to(z[:, None, :], (B, M, z.shape[-1])),
                jnp.broadcast_to(t[None], (B, M, c.time_dim)),
                jnp.broadcast_to(sinusoidal(M, POS_DIM)[None], (B, M, POS_DIM)),
            ],
            axis=-1,
        )
        h = nn.Dense(c.refine_hidden, name="in_proj")(feats)
        for i in range(c.refine_blocks):
            g = nn.LayerNorm(name=f"block_{i}_norm")(h)
            g = nn.Dense(c.refine_hidden, name=f"block_{i}_out")(nn.gelu(nn.Dense(c.refine_hidden, name=f"block_{i}_in")(g)))
            h = h + g
        # zero-initialised correction head (our choice, see the module docstring): v = 0 at the start
        init = nn.initializers.zeros if c.refine_zero_init else nn.initializers.lecun_normal()
        return nn.Dense(self.state_dim, name="out_proj", kernel_init=init)(nn.LayerNorm(name="out_norm")(h))


def refine(net: RefineNet, params, C, z, steps: int):
    """Run the deterministic reverse loop of the module docstring from ``x_S = C``; returns x_0 (B, M, D)."""
    ab = cosine_alpha_bar(steps)
    s_seq = jnp.arange(steps, 0, -1)  # S, S-1, ..., 1

    def body(x, s):
        a, a_prev = ab[s], ab[s - 1]
        v = net.apply({"params": params}, x, z, s)
        x0 = jnp.sqrt(a) * x - jnp.sqrt(1.0 - a) * v
        eps = jnp.sqrt(1.0 - a) * x + jnp.sqrt(a) * v
        return jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * eps, None

    x0, _ = jax.lax.scan(body, C, s_seq)
    return x0


def refine_future(net: RefineNet, params, C, z, H, cfg: PredictorConfig, scale=None, base=None):
    """The refined future ``X_hat`` of Eq. 8 from the coarse future ``C`` (B, M, D).

    Without ``cfg.residual`` this is :func:`refine` from ``x_S = C``. With it, the loop runs on the
    residual future ``(C - H[:, -1]) / scale`` (the units the coarse head predicts in) and the last
    history frame is added back: a refiner whose head outputs zero returns ``H[:, -1] + 0.94 (C - H[:, -1])``
    (for S = 20), a shrink towards "hold the last frame" rather than towards the normalised origin.
    ``base`` (B, M, D): what the residual is taken from instead of the last history frame (the ridge
    forecast of ``residual_base = "linear"``).
    """
    if not cfg.residual:
        return refine(net, params, C, z, cfg.refine_steps)
    base = H[:, -1:, :] if base is None else base
    sc = 1.0 if scale is None else scale[None]
    return base + sc * refine(net, params, (C - base) / sc, z, cfg.refine_steps)


def refine_loss(X_hat, Y):
    """Eq. 8: ``||X_hat - Y||_F^2 / (M D)``, averaged over the batch."""
    return jnp.mean((X_hat - Y) ** 2)


def init_refiner(cfg: PredictorConfig, state_dim: int, key: jax.Array):
    check_config(cfg)
    x = jnp.zeros((1, cfg.n_fut, state_dim), jnp.float32)
    z = jnp.zeros((1, cfg.latent_dim), jnp.float32)
    return RefineNet(cfg, state_dim).init(key, x, z, jnp.asarray(cfg.refine_steps))["params"]
