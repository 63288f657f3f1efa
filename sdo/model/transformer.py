"""Multi-motion Transformer: history -> (latent z, coarse future C), Sec. 3.3 and Table 1 (flax.linen).

Architecture (sizes from ``PredictorConfig``; Table 1 by default):

* each of the ``n_hist`` normalised history frames (D) is projected to ``d_model`` and gets a fixed
  sinusoidal positional encoding;
* ``enc_layers`` pre-LayerNorm encoder layers ``x += MHA(LN(x)); x += FF(LN(x))`` (``heads`` heads,
  FF = Dense(ff_dim) -> GELU -> Dense(d_model)), then a final LayerNorm gives the memory;
* latent ``z``: flatten the memory (n_hist * d_model) -> LayerNorm -> Dense(latent_hidden) -> GELU ->
  Dense(latent_dim);
* ``dec_layers`` pre-LN decoder layers over a learned bank of ``n_fut`` query vectors:
  ``q += SelfMHA(LN(q)); q += CrossMHA(LN(q), memory); q += FF(LN(q))``, then a final LayerNorm;
* coarse future: a residual MLP ``h = q + Dense(d_model)(GELU(Dense(ff_dim)(LN(q))))`` and a
  ``d_model -> D`` projection, giving ``C`` (n_fut, D) per history.

With ``PredictorConfig.residual`` (issue 18) the projection is a zero-initialised *correction* to the
last history frame, ``C = H[:, -1] + scale * Dense(h)`` (``scale`` (n_fut, D) a fixed per-horizon unit,
``sdo.model.train.residual_scale``): a head that outputs zero is exactly "hold the last
frame", and training starts from that forecast instead of from a random one. With
``PredictorConfig.residual_base = "linear"`` the base is the ridge forecast on the history instead of
the last frame (``base`` (B, n_fut, D), computed by the caller from fixed weights:
``sdo.model.linear``), so a zero head is that forecast.

The coarse loss is Eq. 7, :func:`coarse_loss`. Dropout is not part of Table 1; a non-zero
``PredictorConfig.dropout`` is refused rather than silently ignored.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from sdo.config import PredictorConfig


def sinusoidal(n: int, dim: int, offset: float = 0.0) -> jnp.ndarray:
    """Fixed sinusoidal encoding (n, dim) of positions ``offset + 0..n-1`` (Vaswani et al.)."""
    pos = jnp.arange(n, dtype=jnp.float32)[:, None] + offset
    return sinusoidal_of(pos[:, 0], dim)


def sinusoidal_of(pos: jnp.ndarray, dim: int, max_period: float = 10000.0) -> jnp.ndarray:
    """Sinusoidal features (..., dim) of real positions ``pos`` (...): [sin(p w_k), cos(p w_k)]."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / max(half, 1))
    ang = pos[..., None].astype(jnp.float32) * freqs
    out = jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)
    if dim % 2:
        out = jnp.concatenate([out, jnp.zeros(out.shape[:-1] + (1,), out.dtype)], axis=-1)
    return out


def check_config(cfg: PredictorConfig) -> None:
    if cfg.dropout != 0.0:
        raise ValueError(f"PredictorConfig.dropout={cfg.dropout}: Table 1's predictor has no dropout; only 0.0 is supported")
    if cfg.heading_invariant and not cfg.anchor_xy:
        raise ValueError("PredictorConfig: heading_invariant needs anchor_xy (the heading frame turns about "
                         "the last history frame's root)")
    if cfg.d_model % cfg.heads:
        raise ValueError(f"PredictorConfig: d_model={cfg.d_model} is not divisible by heads={cfg.heads}")
    for f in ("n_hist", "n_fut", "d_model", "heads", "ff_dim", "latent_dim", "latent_hidden",
              "refine_steps", "refine_blocks", "refine_hidden", "time_dim"):
        if getattr(cfg, f) < 1:
            raise ValueError(f"PredictorConfig.{f} must be >= 1, got {getattr(cfg, f)}")


class FeedForward(nn.Module):
    d_model: int
    ff_dim: int

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.d_model)(nn.gelu(nn.Dense(self.ff_dim)(x)))


class EncoderLayer(nn.Module):
    d_model: int
    heads: int
    ff_dim: int

    @nn.compact
    def __call__(self, x):
        h = nn.LayerNorm()(x)
        x = x + nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.d_model)(h, h)
        return x + FeedForward(self.d_model, self.ff_dim)(nn.LayerNorm()(x))


class DecoderLayer(nn.Module):
    d_model: int
    heads: int
    ff_dim: int

    @nn.compact
    def __call__(self, q, memory):
        h = nn.LayerNorm()(q)
        q = q + nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.d_model, name="self_attn")(h, h)
        h = nn.LayerNorm()(q)
        q = q + nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.d_model, name="cross_attn")(h, memory)
        return q + FeedForward(self.d_model, self.ff_dim)(nn.LayerNorm()(q))


class CoarsePredictor(nn.Module):
    """``f_theta`` of Eq. 3: normalised history (B, n_hist, D) -> (C (B, n_fut, D), z (B, latent_dim))."""

    cfg: PredictorConfig
    state_dim: int

    @nn.compact
    def __call__(self, H, scale=None, base=None):
        c = self.cfg
        B = H.shape[0]
        x = nn.Dense(c.d_model, name="in_proj")(H) + sinusoidal(c.n_hist, c.d_model)[None]
        for i in range(c.enc_layers):
            x = EncoderLayer(c.d_model, c.heads, c.ff_dim, name=f"enc_{i}")(x)
        memory = nn.LayerNorm(name="enc_norm")(x)

        flat = nn.LayerNorm(name="latent_norm")(memory.reshape(B, -1))
        z = nn.Dense(c.latent_dim, name="latent_out")(nn.gelu(nn.Dense(c.latent_hidden, name="latent_hidden")(flat)))

        queries = self.param("future_queries", nn.initializers.normal(0.02), (c.n_fut, c.d_model))
        q = jnp.broadcast_to(queries[None], (B, c.n_fut, c.d_model))
        for i in range(c.dec_layers):
            q = DecoderLayer(c.d_model, c.heads, c.ff_dim, name=f"dec_{i}")(q, memory)
        q = nn.LayerNorm(name="dec_norm")(q)
        h = q + FeedForward(c.d_model, c.ff_dim, name="out_mlp")(nn.LayerNorm(name="out_mlp_norm")(q))
        if c.residual:
            zero = nn.initializers.zeros
            delta = nn.Dense(self.state_dim, name="out_proj", kernel_init=zero, bias_init=zero)(h)
            b = H[:, -1:, :] if base is None else base
            C = b + (delta if scale is None else delta * scale[None])
        else:
            C = nn.Dense(self.state_dim, name="out_proj")(h)
        return C, z


def coarse_loss(C, Y):
    """Eq. 7: ``||C - Y||_F^2 / (M D)``, averaged over the batch."""
    return jnp.mean((C - Y) ** 2)


def init_coarse(cfg: PredictorConfig, state_dim: int, key: jax.Array):
    """Initial parameters of :class:`CoarsePredictor` for histories of dimension ``state_dim``."""
    check_config(cfg)
    H = jnp.zeros((1, cfg.n_hist, state_dim), jnp.float32)
    return CoarsePredictor(cfg, state_dim).init(key, H)["params"]
