"""sdo.study: the condition -> SDO values rule, the prior file names, role lookups (pure, no JAX)."""
import pytest

from sdo.study import control_references, control_role, prior_filename, resolve_sdo

BASE = {"beta": 0.05, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5, "ungated": False, "w_pos": 1.0}
LOCK = {"beta": 0.1, "lambda_ref": 1.0, "tau_energy": 0.5, "tau_distance": 4.0}


def test_conditions_lock_and_cell():
    assert resolve_sdo(BASE, "baseline", lock=LOCK) == {**BASE, **LOCK, "beta": 0.0}
    assert resolve_sdo(BASE, "ungated", lock=LOCK) == {**BASE, **LOCK, "ungated": True}
    # a paired run takes the lock: its condition alone decides the gate, whatever the stage said
    assert resolve_sdo({**BASE, "ungated": True}, "sdo", lock=LOCK) == {**BASE, **LOCK}
    # a sweep cell keeps the stage's own gate and replaces only the fields it names (as floats)
    assert resolve_sdo({**BASE, "ungated": True}, "sdo", cell={"beta": 1, "other": 3}) == {**BASE, "ungated": True, "beta": 1.0}
    assert resolve_sdo(BASE, "sdo", lock={}) == BASE  # the lock not written yet: the stage's values
    assert BASE["beta"] == 0.05  # the input is not changed


@pytest.mark.parametrize("cond", ["baseline", "ungated", "sdo"])
def test_resolving_a_resolved_config_changes_nothing(cond):
    # the stages re-resolve the config the plan resolved (and hashed): the rule must be idempotent
    once = resolve_sdo(BASE, cond, lock=LOCK)
    assert resolve_sdo(once, cond) == once
    cell = resolve_sdo(BASE, "sdo", cell=LOCK)
    assert resolve_sdo(cell, "sdo", cell=LOCK) == cell


def test_prior_filename_and_roles():
    assert prior_filename("deepmimic/walk") == "prior_deepmimic__walk.npz"
    assert prior_filename("walk_turn") == "prior_walk_turn.npz"
    roles = {"validation": ("a", "b"), "formal": ("f",)}
    assert control_references(None, roles, "validation") == ["a", "b"]
    assert control_references([], roles, "diagnostic") == ["f"]
    assert control_references(["x"], roles, "formal") == ["x"]
    with pytest.raises(ValueError, match="not a control stage"):
        control_role("pretrain")


def test_spec_fields_added_later_keep_run_keys():
    # fields at their default stay out of the resolved config (the run keys of stored runs stay)
    from sdo.config import CalibrationConfig, EnvConfig

    assert "reset_margin" not in EnvConfig().model_dump() and EnvConfig(reset_margin=10).model_dump()["reset_margin"] == 10
    assert "lambda_ref" not in CalibrationConfig().model_dump()
    assert CalibrationConfig(lambda_ref=1.0).model_dump()["lambda_ref"] == 1.0
