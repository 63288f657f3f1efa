"""Prior sanity (issue 18): is the prior's target a state worth being pulled towards?

The SDO bonus (Eq. 20) rewards closeness of the simulated state to the prior's target at the same
reference frame. A policy that tracks the reference perfectly is at the reference frame x_t, so the
bonus it earns is governed by

    d_prior(t)     = d_state(x_t, target_t)          (Eqs. 15-18, the prior's stored scales s_q, s_qd)
    a_perfect(t)   = exp(-d_prior(t) / tau_distance) (Eq. 19)

and the trivial forecast the target must beat is "hold the last frame":

    d_hold_last(t) = d_state(x_t, x_{t-1}).

Both are taken over the prior's valid frames t (t >= n_hist). A prior *passes* on a reference when
median d_prior <= median d_hold_last and mean a_perfect >= ``min_agreement`` at ``goal_tau``
(CalibrationConfig.sanity_*; the issue's goal is 0.9 at the paper's tau_distance = 0.5): then a
perfect tracker earns nearly the full bonus and the paper's locked tau_distance means what it meant.
A prior that is the reference itself has d_prior = 0 and a_perfect = 1 everywhere.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from sdo.reward import agreement, state_distance

SANITY_COLUMNS = ["model", "reference", "role", "tau_distance", "median_d_prior", "median_d_hold_last",
                  "mean_agreement_perfect_tracker"]
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def _pos_quat(layout: Any):
    qb = np.asarray(layout.quat_blocks, int).reshape(-1, 4)
    pos = getattr(layout, "pos_idx", None)
    if pos is None:
        skip = set(qb.ravel().tolist())
        pos = [i for i in range(int(layout.nq)) if i not in skip]
    return np.asarray(pos, int), qb


def perfect_tracker_distances(reference: Any, prior: Any, layout: Any, w=(1.0, 1.0, 1.0)):
    """``(t, d_prior, d_hold_last)`` over the prior's valid frames t >= 1 (module docstring; Eqs. 15-18)."""
    q, qd = np.asarray(reference.qpos, np.float64), np.asarray(reference.qvel, np.float64)
    if len(q) != prior.T:
        raise ValueError(f"prior sanity: reference has {len(q)} frames, its prior {prior.T}")
    pos, qb = _pos_quat(layout)
    t = np.flatnonzero(np.asarray(prior.valid, bool))
    t = t[t >= 1]
    s_q, s_qd = np.asarray(prior.s_q, np.float64), np.asarray(prior.s_qd, np.float64)
    d_prior = state_distance(q[t], qd[t], prior.target_qpos[t], prior.target_qvel[t], s_q, s_qd, pos, qb, w)
    d_hold = state_distance(q[t], qd[t], q[t - 1], qd[t - 1], s_q, s_qd, pos, qb, w)
    return t, np.asarray(d_prior), np.asarray(d_hold)


def sanity_rows(model: str, reference: str, role: str, d_prior, d_hold, taus: Sequence[float]) -> list[dict]:
    """Rows of ``prior_sanity.csv`` (:data:`SANITY_COLUMNS`), one per tau_distance (Eq. 19)."""
    d_prior, d_hold = np.asarray(d_prior, np.float64), np.asarray(d_hold, np.float64)
    if len(d_prior) == 0:
        raise ValueError(f"prior sanity: reference {reference!r} has no valid frames")
    return [{"model": model, "reference": reference, "role": role, "tau_distance": float(tau),
             "median_d_prior": float(np.median(d_prior)), "median_d_hold_last": float(np.median(d_hold)),
             "mean_agreement_perfect_tracker": float(np.mean(agreement(d_prior, float(tau))))} for tau in taus]


def distribution_rows(model: str, reference: str, role: str, d_prior, d_hold) -> list[dict]:
    """Quantiles and means of both distance distributions (for the report's histogram table)."""
    rows = []
    for which, d in (("prior", d_prior), ("hold_last", d_hold)):
        d = np.asarray(d, np.float64)
        row = {"model": model, "reference": reference, "role": role, "distance": which, "n": int(len(d)),
               "mean": float(np.mean(d))}
        row.update({f"q{int(round(100 * p)):02d}": float(np.quantile(d, p)) for p in QUANTILES})
        rows.append(row)
    return rows


def sanity_verdict(rows: Sequence[dict], goal_tau: float, min_agreement: float) -> str | None:
    """None when the prior passes on the reference of ``rows`` (module docstring), else a one-line warning."""
    r = [x for x in rows if abs(x["tau_distance"] - goal_tau) < 1e-12]
    if not r:
        raise ValueError(f"prior sanity: no row at the goal tau_distance {goal_tau}")
    r = r[0]
    bad = []
    if r["median_d_prior"] > r["median_d_hold_last"]:
        bad.append(f"median d_state {r['median_d_prior']:.3g} > hold-last's {r['median_d_hold_last']:.3g}")
    if r["mean_agreement_perfect_tracker"] < min_agreement:
        bad.append(f"perfect-tracker agreement {r['mean_agreement_perfect_tracker']:.3g} < {min_agreement} "
                   f"at tau_distance {goal_tau}")
    if not bad:
        return None
    return (f"prior for {r['reference']!r} ({r['role']}) fails the sanity goal: " + "; ".join(bad)
            + " -- the SDO bonus pulls a policy away from the reference")
