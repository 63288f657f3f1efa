"""scripts/collect_prior.py on a tiny hand-made run store: two calibration runs whose predictors share an
architecture (so their stored ``model`` label is the same) but were trained differently must stay two
rows everywhere, each with its own numbers, instead of being averaged under one label."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import collect_prior  # noqa: E402

LABEL = "d32-L1/1 (0.07M)"


def _run(store: Path, key: str, kind: str, stage: str, results: dict, inputs: dict | None = None,
         artifacts: dict[str, pd.DataFrame] | None = None) -> None:
    d = store / key
    (d / "artifacts").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"kind": kind, "stage": stage, "inputs": inputs or {}}))
    (d / "status.json").write_text(json.dumps({"status": "done"}))
    (d / "results.json").write_text(json.dumps(results))
    for name, df in (artifacts or {}).items():
        df.to_csv(d / "artifacts" / f"{name}.csv", index=False)


def _forecasts(mse_heldout: float, mse_unseen: float) -> pd.DataFrame:
    rows = [{"model": LABEL, "split": split, "horizon": h, "forecast": f, "mse": m if f == "refined" else 1.0}
            for split, m in (("heldout", mse_heldout), ("unseen", mse_unseen)) for h in (1, 5, 15, 30)
            for f in ("refined", "hold_last")]
    return pd.DataFrame(rows)


def _sanity(median: float) -> pd.DataFrame:
    return pd.DataFrame([{"model": LABEL, "reference": "walk_turn", "role": "formal", "tau_distance": 0.5,
                          "median_d_prior": median, "median_d_hold_last": 0.03,
                          "mean_agreement_perfect_tracker": 0.9}])


def test_same_architecture_two_trainings_stay_apart(tmp_path):
    store, out = tmp_path / "runs", tmp_path / "out"
    for key, stage, ho, un, med in (("aaaa", "a", 0.5, 0.4, 0.02), ("bbbb", "b", 0.7, 0.6, 0.05)):
        _run(store, f"p{key}", "pretrain", f"predictor_{stage}", {"params": {"total": 10}, "coarse_steps_run": 1})
        _run(store, f"c{key}", "calibration", f"calibration_{stage}", {"model": LABEL},
             inputs={"predictor": f"p{key}"},
             artifacts={"forecast_baselines": _forecasts(ho, un), "prior_sanity": _sanity(med)})
    assert collect_prior.main(["--store", str(store), "--out", str(out)]) == 0
    pred = pd.read_csv(out / "predictors.csv").set_index("stage")
    assert pred.loc["predictor_a", "model"] == f"{LABEL} [calibration_a]"
    assert pred.loc["predictor_b", "model"] == f"{LABEL} [calibration_b]"
    assert pred.loc["predictor_a", "mean_heldout_refined_mse"] == 0.5
    assert pred.loc["predictor_b", "mean_unseen_refined_mse"] == 0.6
    san = pd.read_csv(out / "prior_sanity.csv").set_index("model")["median_d_prior"]
    assert san[f"{LABEL} [calibration_a]"] == 0.02 and san[f"{LABEL} [calibration_b]"] == 0.05
    assert json.loads((out / "right_sized.json").read_text())["stage"] == "predictor_a"


def test_distinct_labels_are_kept_as_stored(tmp_path):
    store, out = tmp_path / "runs", tmp_path / "out"
    _run(store, "p1", "pretrain", "predictor_x", {"params": {"total": 10}})
    _run(store, "c1", "calibration", "calibration_x", {"model": LABEL}, inputs={"predictor": "p1"},
         artifacts={"forecast_baselines": _forecasts(0.5, 0.4)})
    assert collect_prior.main(["--store", str(store), "--out", str(out)]) == 0
    assert pd.read_csv(out / "predictors.csv")["model"].tolist() == [LABEL]


def test_floors_fall_back_to_a_predictor_whose_weights_are_here():
    pred = pd.DataFrame([
        {"run": "big", "model": "table1", "weights_bytes": None, "mean_heldout_refined_mse": 0.58},
        {"run": "small", "model": "s", "weights_bytes": 3.0e6, "mean_heldout_refined_mse": 0.59},
        {"run": "worse", "model": "xs", "weights_bytes": 2.0e6, "mean_heldout_refined_mse": 0.70},
    ])
    chosen = pred.iloc[0].to_dict()
    assert collect_prior._floors_model(pred, chosen)["run"] == "small"
    assert collect_prior._floors_model(pred, pred.iloc[2].to_dict())["run"] == "worse"  # its weights are here
    assert collect_prior._floors_model(pred.iloc[:1], chosen) is None
