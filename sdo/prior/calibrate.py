"""Expert calibration (Sec. 3.6): fixed state scales, latent statistics and energy quantiles.

On the calibration clips only:

* ``state_mean``, ``state_std`` (D): per-dimension statistics over every frame (std floored at
  ``sdo.model.windows.STD_FLOOR``). These are the *state scales* of the reward: ``s_q = state_std[:nq]``,
  ``s_qd = state_std[nq:]`` (Eqs. 15-16) and the normalisers of the energy-error analysis.
* The frozen predictor runs on every calibration window. Its inputs are normalised with the
  *predictor's own* statistics (the pretraining corpus mean/std stored in the ``PredictorBundle``),
  because that is the space the model was trained in; re-normalising with calibration statistics would
  feed the frozen network a shifted input distribution. So the calibration does not change what the
  model sees; it fixes how its outputs are judged.
* ``z_mu``, ``z_sigma`` (latent_dim): per-dimension mean and population std of z over the windows.
* ``lat_q50``, ``lat_q95``: quantiles of the raw latent deviation (Eq. 9) with those statistics;
  ``ref_q50``, ``ref_q95``: quantiles of the raw refinement deviation (Eq. 12, normalised space).

The artifact is frozen: ``save_calibration`` writes a checksummed, byte-deterministic npz (see
``sdo.prior.artifacts``) with the window count, the calibration clip names and the predictor's
config fingerprint; ``load_calibration`` refuses a corrupt file or one made for another predictor.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from sdo import energy
from sdo.config import CalibrationConfig
from sdo.model.train import PredictorBundle, predict_chunked
from sdo.model.forecast import eval_windows, model_inputs
from sdo.model.windows import clip_states, state_stats
from sdo.prior.artifacts import ArtifactError, read_npz, write_npz

KIND, FORMAT = "calibration", "sdo.calibration/1"
_ARRAYS = ("state_mean", "state_std", "z_mu", "z_sigma")
_SCALARS = ("lat_q50", "lat_q95", "ref_q50", "ref_q95")


@dataclass(frozen=True, eq=False)
class Calibration:
    state_mean: np.ndarray
    state_std: np.ndarray
    z_mu: np.ndarray
    z_sigma: np.ndarray
    lat_q50: float
    lat_q95: float
    ref_q50: float
    ref_q95: float
    n_windows: int
    clips: tuple[str, ...]
    predictor_fingerprint: str
    predictor_params_sha256: str
    energy_clip: float = 3.0
    sha256: str | None = field(default=None, compare=False)

    def E_lat(self, z):
        """Eq. 11: robust-scaled latent deviation of z (..., latent_dim)."""
        return energy.robust_scale(energy.latent_deviation(z, self.z_mu, self.z_sigma), self.lat_q50,
                                   self.lat_q95, self.energy_clip)

    def E_ref(self, refined, coarse):
        """Eq. 13: robust-scaled refinement deviation of (..., M, D) futures in normalised space."""
        return energy.robust_scale(energy.refinement_deviation(refined, coarse), self.ref_q50, self.ref_q95,
                                   self.energy_clip)


def _nq_of(clip: Any, D: int) -> int:
    """qpos width of a clip (a Trajectory, a (qpos, qvel) pair); a bare (T, D) state counts as all qpos."""
    q = getattr(clip, "qpos", None)
    if q is None and isinstance(clip, (tuple, list)) and len(clip) == 2:
        q = clip[0]
    return int(np.shape(q)[1]) if q is not None else D


def calibrate(
    clips: Mapping[str, Any], calibration: Sequence[str], bundle: PredictorBundle, cfg: CalibrationConfig
) -> Calibration:
    """Calibrate on ``clips[name]`` for ``name in calibration`` only (other clips are never read)."""
    names = tuple(calibration)
    if not names:
        raise ValueError("calibrate: the calibration role lists no clips")
    missing = [n for n in names if n not in clips]
    if missing:
        raise ValueError(f"calibrate: calibration clips not in the corpus: {missing}")
    states = [clip_states(clips[n], f"calibration clip {n!r}") for n in names]
    D = bundle.state_dim
    for n, x in zip(names, states):
        if x.shape[1] != D:
            raise ValueError(f"calibrate: clip {n!r} has state dimension {x.shape[1]}, the predictor expects {D}")
    mean, std = state_stats(states)
    nq = _nq_of(clips[names[0]], D)
    std = np.concatenate([np.maximum(std[:nq], cfg.scale_floor_q), np.maximum(std[nq:], cfg.scale_floor_qd)])
    c = bundle.cfg
    H, _, off = eval_windows(states, c.n_hist, c.n_fut)
    if len(H) < 2:
        raise ValueError(f"calibrate: calibration clips give {len(H)} windows; need at least 2 "
                         f"(each clip needs >= {c.n_hist + c.n_fut} frames)")
    out = predict_chunked(bundle.params, c, model_inputs(H, bundle, off)[0])
    z = out["z"].astype(np.float64)
    if not np.all(np.isfinite(z)) or not np.all(np.isfinite(out["refined"])):
        raise ValueError("calibrate: the predictor produced non-finite outputs on calibration windows")
    z_mu, z_sigma = z.mean(axis=0), z.std(axis=0)
    e_lat = energy.latent_deviation(z, z_mu, z_sigma)
    e_ref = energy.refinement_deviation(out["refined"].astype(np.float64), out["coarse"].astype(np.float64))
    q = lambda e, p: float(np.quantile(e, p))  # noqa: E731
    return Calibration(mean, std, z_mu, z_sigma, q(e_lat, 0.5), q(e_lat, 0.95), q(e_ref, 0.5), q(e_ref, 0.95),
                       int(len(H)), names, bundle.fingerprint, bundle.params_sha256,
                       float(cfg.energy_clip))


def calibrate_dataset(dataset: Any, bundle: PredictorBundle, cfg: CalibrationConfig) -> Calibration:
    """:func:`calibrate` on a ``MotionDataset`` (its ``trajectories`` and ``roles['calibration']``)."""
    if "calibration" not in dataset.roles:
        raise ValueError("calibrate_dataset: the dataset has no 'calibration' role")
    return calibrate(dataset.trajectories, dataset.roles["calibration"], bundle, cfg)


def save_calibration(cal: Calibration, path) -> str:
    """Write the frozen artifact atomically; returns its sha256."""
    arrays = {k: np.asarray(getattr(cal, k), np.float64) for k in _ARRAYS}
    meta = {k: float(getattr(cal, k)) for k in _SCALARS}
    meta.update(n_windows=int(cal.n_windows), clips=list(cal.clips), predictor_fingerprint=cal.predictor_fingerprint,
                predictor_params_sha256=cal.predictor_params_sha256, energy_clip=float(cal.energy_clip))
    return write_npz(path, arrays, meta, KIND, FORMAT)


def load_calibration(path, bundle: PredictorBundle | None = None) -> Calibration:
    """Load and verify; with ``bundle``, also refuse an artifact made for a different predictor."""
    arrays, meta = read_npz(path, KIND, FORMAT)
    missing = [k for k in _ARRAYS if k not in arrays]
    if missing:
        raise ArtifactError(f"{path}: calibration artifact lacks {missing}")
    cal = Calibration(**{k: arrays[k] for k in _ARRAYS}, **{k: float(meta[k]) for k in _SCALARS},
                      n_windows=int(meta["n_windows"]), clips=tuple(meta["clips"]),
                      predictor_fingerprint=meta["predictor_fingerprint"],
                      predictor_params_sha256=meta["predictor_params_sha256"], energy_clip=float(meta["energy_clip"]),
                      sha256=meta["sha256"])
    if bundle is not None:
        if (cal.predictor_fingerprint, cal.predictor_params_sha256) != (bundle.fingerprint, bundle.params_sha256):
            raise ArtifactError(f"{path}: calibration was made for predictor {cal.predictor_params_sha256[:12]} "
                                f"(config {cal.predictor_fingerprint[:12]}), not this one "
                                f"({bundle.params_sha256[:12]}, config {bundle.fingerprint[:12]})")
        if len(cal.state_std) != bundle.state_dim or len(cal.z_mu) != bundle.cfg.latent_dim:
            raise ArtifactError(f"{path}: calibration dimensions do not match the predictor")
    return cal
