"""The study's vocabulary, in one place: roles, stage kinds, conditions, the swept SDO fields, the rule
that turns a run's condition (and its sweep cell or validation lock) into the SDO values it trains with,
and the names of the files a stage hands to the next one.

Pure Python (no JAX, no numpy, no pydantic): the engine (plan, stages), the report source, the
figures and the scripts all read these, so a rule changes in one place.
"""
from __future__ import annotations

from typing import Any, Mapping

# the four data roles of a dataset (Sec. 4.2), in the order the report lists them
ROLES = ("pretrain", "calibration", "validation", "formal")

# stage kinds; the control kinds train and evaluate policies, each tracking the trajectories of a
# data role when the stage's ``env.references`` is empty
CONTROL_KINDS = ("validation", "diagnostic", "formal")
KINDS = ("dataset", "pretrain", "calibration", *CONTROL_KINDS)
CONTROL_ROLE = {"validation": "validation", "diagnostic": "formal", "formal": "formal"}

# conditions of a run: baseline (no SDO term), ungated (c = 1, Eq. 22), sdo (Eq. 20)
CONDITIONS = ("baseline", "ungated", "sdo")
FORMAL_CONDITIONS = ("baseline", "sdo")  # the paired comparison (Sec. 4.4)

# the SDO fields a validation stage sweeps and locks (Sec. 4.3)
SWEPT = ("beta", "lambda_ref", "tau_energy", "tau_distance")
SWEPT_SYMBOLS = {"beta": "β", "lambda_ref": "λ", "tau_energy": "τE", "tau_distance": "τd"}


def resolve_sdo(base: Mapping[str, Any], condition: str, cell: Mapping[str, Any] | None = None,
                lock: Mapping[str, Any] | None = None) -> dict:
    """The SDO values (an ``SDOConfig`` dump) a run trains with.

    ``base`` is the stage's ``sdo:`` settings (or a run's already resolved ones: the rule is
    idempotent). ``lock`` is the locked values of the validation stage a diagnostic or formal run
    takes (``{}`` while that lock is not written yet): they replace the swept fields, and the
    condition alone decides the gate. ``cell`` (a validation run's swept values) replaces the swept
    fields it names. Then ``ungated`` sets c = 1 (Eq. 22) and ``baseline`` sets beta = 0 (Eq. 6 with
    r_SDO = 0: the baseline's reward exactly; the config says what ran).
    """
    vals = dict(base)
    if lock is not None:
        vals.update({k: lock[k] for k in SWEPT if k in lock})
        vals["ungated"] = condition == "ungated"
    if cell:
        vals.update({k: float(v) for k, v in cell.items() if k in SWEPT})
    if condition == "ungated":
        vals["ungated"] = True
    if condition == "baseline":
        vals["beta"] = 0.0
    return vals


def control_role(kind: str) -> str:
    """The data role a control stage of ``kind`` tracks when ``env.references`` is empty."""
    try:
        return CONTROL_ROLE[kind]
    except KeyError:
        raise ValueError(f"stage kind {kind!r} is not a control stage ({', '.join(CONTROL_KINDS)})") from None


def control_references(env_references: list[str] | None, roles: Mapping[str, Any], kind: str) -> list[str]:
    """The reference trajectories a control run tracks: ``env.references``, else its kind's data role."""
    return list(env_references or roles.get(control_role(kind), ()))


def prior_filename(reference: str) -> str:
    """The calibration stage's artifact holding the prior of ``reference`` (``deepmimic/walk`` ->
    ``prior_deepmimic__walk.npz``: an artifact name has no folder)."""
    return "prior_" + reference.replace("/", "__") + ".npz"
