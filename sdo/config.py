"""Configuration models shared by every layer and stage (pydantic, strict, unknown keys rejected).

These are the typed settings that the spec files (``experiments/*.yaml``) resolve into. Every layer
takes its own config object from here, so a field means the same thing everywhere. Defaults are the
paper's (Table 1, Table 4, Secs. 4.3-4.4) or LocoMuJoCo 1.0's where the paper is silent.
"""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_serializer, model_validator

# value constraints (checked when a spec is loaded, before anything runs; a refusal names the field)
Pos = Annotated[int, Field(ge=1)]  # a size or count
Seed = Annotated[int, Field(ge=0, lt=2**31)]


class Strict(BaseModel):
    """Base: strict types, unknown keys rejected, immutable."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------- data
class AdapterSource(Strict):
    """Extra clips from a file in another format (see ``sdo.data.adapters``)."""

    format: Literal["locomujoco", "beyondmimic"]
    path: str = Field(min_length=1)
    collection: str = "external"
    name: str | None = None


class RolesConfig(Strict):
    """The four data roles of Sec. 4.2, as clip lists ("collection/clip" or "collection/*")."""

    pretrain: list[str]
    calibration: list[str]
    validation: list[str]
    formal: list[str] = Field(default_factory=lambda: ["walk_turn"])
    # pairs of roles allowed to share clips, e.g. [["pretrain", "calibration"]]
    allow_overlap: list[tuple[str, str]] = Field(default_factory=list)


class ReferenceConfig(Strict):
    """A composed control reference (Sec. 4.1: coupled turning and walking)."""

    name: str = "walk_turn"
    segments: list[str] = Field(
        default_factory=lambda: [
            "walker/0walk_forward",
            "walker/turn_left0",
            "walker/0walk_forward",
            "walker/turn_right0",
            "walker/0walk_forward",
            "walker/turn_left1",
            "walker/0walk_forward",
            "walker/turn_right1",
        ]
    )
    min_duration_s: float = Field(10.0, gt=0)
    blend_s: float = Field(0.1, ge=0)


class DatasetConfig(Strict):
    collections: list[str] = Field(default_factory=lambda: ["deepmimic", "walker"])
    rate_hz: float = Field(100.0, gt=0)
    mirror: bool = False  # add left-right mirrored copies of every clip ("<name>_mirror")
    loop_cycles: int = Field(1, ge=1)  # looping clips are cycled this many times, root carried forward
    roles: RolesConfig
    references: list[ReferenceConfig] = Field(default_factory=lambda: [ReferenceConfig()])
    adapters: list[AdapterSource] = Field(default_factory=list)
    from_file: str | None = None  # load an exported dataset file instead of building from pybullet


# ---------------------------------------------------------------------------------------- predictor
RIDGE_ALPHAS = (0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)


class PredictorConfig(Strict):
    """Table 1 at full size by default."""

    n_hist: Pos = 3
    n_fut: Pos = 30
    d_model: Pos = 512
    heads: Pos = 8
    enc_layers: Pos = 6
    dec_layers: Pos = 6
    ff_dim: Pos = 2048
    latent_dim: Pos = 256
    latent_hidden: Pos = 1024
    refine_steps: Pos = 20
    refine_blocks: Pos = 6
    refine_hidden: Pos = 1024
    time_dim: Pos = 256
    dropout: float = Field(0.0, ge=0, lt=1)
    # zero-initialised refiner output layer: the refiner starts from (a shrunk copy of) the coarse
    # future and learns corrections to it (sdo/model/refiner.py)
    refine_zero_init: bool = True
    # express each window relative to its last history frame's root x, y (translation invariance in
    # the ground plane; see sdo.model.windows.anchor_windows). The predicted target gets it added back.
    anchor_xy: bool = True
    # issue 18: predict the future *relative to the last history frame* (coarse head and refiner both
    # work on the residual, so a zero head is "hold the last frame"; sdo/model/transformer.py) and feed
    # the model windows in the last history frame's heading frame (yaw removed: sdo.model.windows).
    # Off by default so that stored predictors keep their identities; the study specs turn them on.
    residual: bool = False
    heading_invariant: bool = False
    # what the residual heads correct: the last history frame ("last": a zero head is hold-last) or the
    # ridge forecast on the history windows, fitted in closed form on the training windows when training
    # starts and kept fixed (``"linear"``: a zero head is the ridge forecast; sdo/model/linear.py)
    residual_base: Literal["last", "linear"] = "last"
    # the "linear" base's penalties (normalised, flattened history; the bias is free): per horizon the
    # one with the lowest error on windows the fit did not use (sdo.model.linear.select_ridge)
    residual_ridge_alphas: tuple[Annotated[float, Field(ge=0)], ...] = Field(RIDGE_ALPHAS, min_length=1)

    @model_serializer(mode="wrap")
    def _identity_stable(self, handler):
        # fields added after predictors were stored stay out of the dump while at their defaults, so a
        # stored bundle's config fingerprint and every stored run's key stay what they were
        out = handler(self)
        if isinstance(out, dict):
            for k, default in (("residual", False), ("heading_invariant", False), ("residual_base", "last"),
                               ("residual_ridge_alphas", RIDGE_ALPHAS)):
                if k in out and out[k] == default and type(out[k]) is type(default):
                    out.pop(k, None)
        return out

    @model_validator(mode="after")
    def _heads_divide(self) -> "PredictorConfig":
        if self.d_model % self.heads:
            raise ValueError(f"heads={self.heads} does not divide d_model={self.d_model}")
        if self.residual_base != "last" and not self.residual:
            raise ValueError(f"residual_base={self.residual_base!r} needs residual: true")
        return self


class PredictorTrainConfig(Strict):
    batch_size: Pos = 256
    learning_rate: float = Field(3e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    coarse_steps: Pos = 20000
    refine_train_steps: Pos = 20000
    eval_every: Pos = 500
    patience: Pos = 10  # evaluations without held-out improvement before early stop
    heldout_fraction: float = Field(0.1, gt=0, lt=1)
    # Cross-fitting: this fraction of the *training* windows (contiguous leak-free blocks per clip) is
    # kept away from stage 1 and is the refiner's training set in stage 2, so the refiner learns to
    # correct the coarse errors of windows the Transformer has not memorised. 0 = both stages train on
    # all training windows (a Transformer that overfits leaves the refiner nothing real to correct).
    refine_fraction: float = Field(0.3, ge=0, lt=1)
    refine_learning_rate: float | None = Field(None, gt=0)  # stage 2's learning rate (None: learning_rate)
    checkpoint_every: Pos = 1000
    max_grad_norm: float = Field(1.0, gt=0)


# -------------------------------------------------------------------------------------- calibration
class CalibrationConfig(Strict):
    energy_clip: float = Field(3.0, gt=0)  # Eq. 10's clip
    horizons: list[Pos] = Field(default_factory=lambda: [1, 5, 15, 30], min_length=1)  # Sec. 4.5
    bootstrap_resamples: Pos = 1000
    bootstrap_seed: Seed = 0
    # Floors on the expert state scales s_q, s_qd (Eqs. 15-16). A degree of freedom that barely moves
    # in the calibration clips (root height in walking: std ~1 cm) would otherwise turn millimetre
    # errors into distances of hundreds, and the agreement gate exp(-d/tau) would be 0 everywhere.
    # Units: metres / radians for qpos, m/s / rad/s for qvel. 0 disables the floor.
    scale_floor_q: float = Field(0.05, ge=0)
    scale_floor_qd: float = Field(0.5, ge=0)
    # issue 18: prior sanity (sdo.prior.sanity): a perfect tracker's mean agreement exp(-d/tau) is
    # reported at these tau_distance values, and a prior that fails the goal on a formal reference
    # (median d_state above hold-last's, or agreement below sanity_min_agreement at sanity_goal_tau)
    # gets a warning in the stage's results and the report
    sanity_tau_distance: list[float] = Field(default_factory=lambda: [0.5, 4.0, 16.0])
    sanity_goal_tau: float = Field(0.5, gt=0)
    sanity_min_agreement: float = Field(0.9, ge=0, le=1)
    # ridge penalty of the linear forecast baseline (sdo.model.forecast), in the normalised state
    forecast_ridge_alpha: float = Field(1.0, ge=0)
    # block length (windows) of the block bootstrap of the within-clip / pooled Spearman table;
    # 0 = the horizon M (n_fut): windows further apart than M share no future frame
    bootstrap_block: int = Field(0, ge=0)
    # lambda_ref of E_SDO = E_lat + lambda_ref E_ref (Eq. 4) in the energy-error table (Sec. 4.5, Fig. 4);
    # the paper's Eq. 23 value
    lambda_ref: float = Field(2.0, ge=0)

    @model_serializer(mode="wrap")
    def _identity_stable(self, handler):
        # fields added after runs were stored stay out of the dump while at their defaults (stored run keys stay)
        out = handler(self)
        if isinstance(out, dict):
            defaults = {"sanity_tau_distance": [0.5, 4.0, 16.0], "sanity_goal_tau": 0.5,
                        "sanity_min_agreement": 0.9, "forecast_ridge_alpha": 1.0, "bootstrap_block": 0,
                        "lambda_ref": 2.0}
            for k, v in defaults.items():
                if out.get(k) == v:
                    out.pop(k, None)
        return out


# -------------------------------------------------------------------------------------------- control
class MimicConfig(Strict):
    """LocoMuJoCo 1.0 MimicReward (its mimic example's weights)."""

    w_qpos: float = Field(0.4, ge=0)
    w_qvel: float = Field(0.2, ge=0)
    w_rpos: float = Field(0.5, ge=0)
    w_rquat: float = Field(0.3, ge=0)
    w_rvel: float = Field(0.1, ge=0)
    k_qpos: float = Field(10.0, ge=0)
    k_qvel: float = Field(2.0, ge=0)
    k_rpos: float = Field(100.0, ge=0)
    k_rquat: float = Field(10.0, ge=0)
    k_rvel: float = Field(0.1, ge=0)
    action_penalty: float = Field(0.01, ge=0)
    sites: list[str] = Field(
        default_factory=lambda: ["upper_body", "right_hand", "left_hand", "right_foot", "left_foot"]
    )


class EnvConfig(Strict):
    # trajectories to track (dataset names); None = the stage's role: the validation subset for a
    # validation stage, the formal reference for diagnostic and formal stages
    references: list[str] | None = None
    episode_steps: Pos = 1000
    physics_dt: float = Field(0.002, gt=0)
    substeps: Pos = 5
    height_tolerance: float = Field(0.3, gt=0)
    orientation_tolerance: float = Field(1.0, gt=0)  # radians of root-orientation error before termination
    solver_iterations: Pos = 4
    ls_iterations: Pos = 4
    # the constraint solver; None keeps the model's own (the exported humanoid's is Newton). CG at 4 / 4
    # is about as far from a converged solve as Newton at 2 / 2 and 20 % faster on an H200
    # (reports/bench/profile_gpu_h200_20261215.jsonl)
    solver: Literal["Newton", "CG"] | None = None
    # the physics implementation (sdo/control/physics.py): MJX's JAX one (None, the default) or MuJoCo
    # Warp (needs warp-lang and a CUDA GPU; about 3x the JAX rate at 4 / 4 iterations on one H100).
    # Unset stays out of the resolved config, so runs stored before the field existed keep their keys
    backend: Literal["jax", "warp"] | None = None
    # a reset draws its start frame so that at least min(reset_margin, L // 2) reference frames follow it
    # (an episode never starts at the reference's end; sdo/control/env.py)
    reset_margin: int = Field(50, ge=0)
    mimic: MimicConfig = Field(default_factory=MimicConfig)

    @model_serializer(mode="wrap")
    def _identity_stable(self, handler):
        # fields added after runs were stored stay out of the dump while unset (or at their default), so
        # the resolved config, and with it every stored run's key, is what it was before they existed
        out = handler(self)
        if isinstance(out, dict):
            for k in ("solver", "backend"):
                if out.get(k) is None:
                    out.pop(k, None)
            if out.get("reset_margin") == 50:
                out.pop("reset_margin", None)
        return out


class PPOConfig(Strict):
    """Table 4 / LocoMuJoCo 1.0 defaults."""

    total_timesteps: Pos = 300_000_000
    num_envs: Pos = 2048
    num_steps: Pos = 200
    update_epochs: Pos = 4
    num_minibatches: Pos = 32
    learning_rate: float = Field(1e-4, gt=0)
    adam_eps: float = Field(1e-5, gt=0)
    max_grad_norm: float = Field(0.5, gt=0)
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip_eps: float = Field(0.2, gt=0)
    clip_value: bool = True
    vf_coef: float = Field(0.5, ge=0)
    ent_coef: float = Field(0.0, ge=0)
    hidden: list[Pos] = Field(default_factory=lambda: [512, 256], min_length=1)
    activation: Literal["tanh", "relu"] = "tanh"
    action_std: float = Field(0.2, gt=0)
    normalize_obs: bool = True
    normalize_reward: bool = True
    checkpoint_every: Pos = 10  # updates
    # the MLPs' compute dtype (sdo/control/ppo.py `_mlp`): None keeps float32 throughout; bfloat16 runs
    # their products and hidden activations in bfloat16 (float32 accumulation, parameters and Adam).
    # Unset stays out of the resolved config, so runs stored before the field existed keep their keys
    compute_dtype: Literal["float32", "bfloat16"] | None = None

    @model_serializer(mode="wrap")
    def _identity_stable(self, handler):
        out = handler(self)
        if isinstance(out, dict) and out.get("compute_dtype") is None:
            out.pop("compute_dtype", None)
        return out

    @model_validator(mode="after")
    def _divisible(self) -> "PPOConfig":
        batch = self.num_envs * self.num_steps
        if batch % self.num_minibatches:
            raise ValueError(
                f"num_envs*num_steps={batch} is not divisible by num_minibatches={self.num_minibatches}"
            )
        return self

    @property
    def num_updates(self) -> int:
        return max(1, self.total_timesteps // (self.num_envs * self.num_steps))


class SDOConfig(Strict):
    """Eqs. 14-22 settings; the formal values of Eq. 23 by default."""

    beta: float = Field(0.05, ge=0)
    lambda_ref: float = Field(2.0, ge=0)
    tau_energy: float = Field(1.0, gt=0)
    tau_distance: float = Field(0.5, gt=0)
    w_pos: float = Field(1.0, ge=0)
    w_vel: float = Field(1.0, ge=0)
    w_rot: float = Field(1.0, ge=0)
    ungated: bool = False  # c_t = 1 (Eq. 22)


class EvalConfig(Strict):
    """Sec. 4.4's common evaluator."""

    num_envs: Pos = 32
    steps: Pos = 1000
    beta_eval: float = Field(0.0, ge=0)
    deterministic: bool = True
