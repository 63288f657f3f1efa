"""Collect the calibration stage's issue-18 tables from a run store into one report folder.

    python scripts/collect_prior.py --store /tmp/prior18/runs --out reports/energy/cpu [--dataset data/dataset.npz]

For every finished calibration run of the store (one per predictor configuration) it concatenates
``forecast_baselines.csv`` (model, split, horizon, forecast, mse), ``forecast_baselines_parts.csv``,
``prior_sanity.csv`` (model, reference, role, tau_distance, median_d_prior, median_d_hold_last,
mean_agreement_perfect_tracker), ``prior_sanity_dist.csv``, ``spearman.csv`` / ``spearman_within.csv``
(with a ``model`` column) and ``roles.csv``; writes ``predictors.csv`` (per pretraining run: model,
parameters, weight-file bytes, steps run, early stops, wall time, mean held-out / unseen refined MSE
in the common evaluation space) and ``right_sized.json`` (the configuration with the lowest mean
held-out refined MSE over the horizons, the selection rule of issue 18). With ``--dataset`` it also
measures the state-scale floors (CalibrationConfig.scale_floor_q / _qd) on the right-sized predictor:
the formal prior's d_state distributions with the floors and with none (``scale_floors.csv``). Every
file is written atomically. Nothing here is typed in by hand: all numbers come from the store.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.tables import atomic_write_text  # noqa: E402


def _runs(store: Path, kind: str):
    for d in sorted(store.iterdir()):
        c, st = d / "config.json", d / "status.json"
        if not (c.is_file() and st.is_file()):
            continue
        cfg, status = json.loads(c.read_text()), json.loads(st.read_text())
        if cfg.get("kind") == kind and status.get("status") == "done":
            yield d, cfg


def _csv(out: Path, name: str, df: pd.DataFrame) -> None:
    atomic_write_text(out / name, df.to_csv(index=False))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, default=None, help="measure the scale floors on this dataset file")
    a = ap.parse_args(argv)
    if not a.store.is_dir():
        print(f"collect_prior: error: --store {a.store}: not a directory", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    tables: dict[str, list] = {k: [] for k in ("forecast_baselines", "forecast_baselines_parts", "prior_sanity",
                                               "prior_sanity_dist", "spearman", "spearman_within")}
    roles, results, cal_of = None, {}, {}
    cals = [(d, cfg, json.loads((d / "results.json").read_text())) for d, cfg in _runs(a.store, "calibration")]
    n_label = Counter(res.get("model", d.name) for d, _, res in cals)
    for d, cfg, res in cals:
        # the label names the architecture only: predictors that share it (trained differently) are
        # told apart by their calibration stage's name
        model = res.get("model", d.name)
        if n_label[model] > 1:
            model = f"{model} [{cfg.get('stage', d.name)}]"
        results[model] = {k: res.get(k) for k in ("prior_warnings", "forecast_summary", "priors", "unseen_clips",
                                                  "scale_floor_q", "scale_floor_qd", "n_windows")}
        results[model]["calibration_run"] = d.name
        results[model]["stage"] = cfg.get("stage")
        cal_of[model] = d
        for name in tables:
            p = d / "artifacts" / f"{name}.csv"
            if p.is_file():
                df = pd.read_csv(p)
                if "model" in df.columns:
                    df["model"] = model  # one calibration run, one predictor
                else:
                    df.insert(0, "model", model)
                tables[name].append(df)
        if roles is None and (d / "artifacts" / "roles.csv").is_file():
            roles = pd.read_csv(d / "artifacts" / "roles.csv")
    if not results:
        print(f"collect_prior: error: --store {a.store}: no finished calibration run", file=sys.stderr)
        return 2
    for name, parts in tables.items():
        if parts:
            _csv(a.out, f"{name}.csv", pd.concat(parts, ignore_index=True))
    if roles is not None:
        _csv(a.out, "roles.csv", roles)
    atomic_write_text(a.out / "calibration_results.json", json.dumps(results, indent=2, sort_keys=True))

    # predictors: size, weights, training, and the common-space held-out / unseen errors
    fc = pd.concat(tables["forecast_baselines"], ignore_index=True) if tables["forecast_baselines"] else None
    rows = []
    for d, cfg in _runs(a.store, "pretrain"):
        res = json.loads((d / "results.json").read_text())
        w = d / "artifacts" / "predictor.msgpack"
        row = {"stage": cfg.get("stage"), "run": d.name, "params": (res.get("params") or {}).get("total"),
               "weights_bytes": w.stat().st_size if w.is_file() else None,
               "coarse_steps_run": res.get("coarse_steps_run"), "refine_steps_run": res.get("refine_steps_run"),
               "coarse_stopped_early": res.get("coarse_stopped_early"),
               "refine_stopped_early": res.get("refine_stopped_early"), "wall_s": res.get("wall_s")}
        # its calibration run (the one whose predictor input is this run)
        for model, cd in cal_of.items():
            ccfg = json.loads((cd / "config.json").read_text())
            if d.name in json.dumps(ccfg.get("inputs", {})):
                row["model"] = model
                if fc is not None:
                    g = fc[(fc["model"] == model) & (fc["forecast"] == "refined")]
                    for split in ("heldout", "unseen"):
                        v = g[g["split"] == split]["mse"]
                        row[f"mean_{split}_refined_mse"] = float(v.mean()) if len(v) else None
        rows.append(row)
    pred = pd.DataFrame(rows)
    _csv(a.out, "predictors.csv", pred)
    choice = None
    if len(pred) and "mean_heldout_refined_mse" in pred and pred["mean_heldout_refined_mse"].notna().any():
        best = pred.loc[pred["mean_heldout_refined_mse"].idxmin()]
        choice = {"rule": "lowest mean held-out refined MSE over horizons (common evaluation space)",
                  **{k: (None if pd.isna(v) else v) for k, v in best.to_dict().items()}}
        atomic_write_text(a.out / "right_sized.json", json.dumps(choice, indent=2, sort_keys=True, default=str))
    if a.dataset is not None and choice is not None:
        floors_of = _floors_model(pred, choice)
        if floors_of is None:
            print(f"collect_prior: no predictor weights in {a.store}; scale_floors.csv not rebuilt", file=sys.stderr)
        else:
            if floors_of["run"] != choice["run"]:
                print(f"collect_prior: {choice['model']}'s weights are not in the store; the scale-floor "
                      f"analysis uses {floors_of['model']}", file=sys.stderr)
            _scale_floors(a, floors_of, cal_of[floors_of["model"]])
    print(json.dumps({"out": str(a.out), "models": sorted(results), "right_sized": choice and choice["model"]}))
    return 0


def _floors_model(pred: pd.DataFrame, choice: dict) -> dict | None:
    """The predictor the scale-floor analysis rebuilds priors with: the chosen one when its weights are
    in the store, else the one with the lowest held-out error among those whose weights are (the
    Table 1 predictor's 246 MB do not come back from a GPU call); None when no weights are there."""
    if choice.get("weights_bytes") is not None and pd.notna(choice.get("weights_bytes")):
        return choice
    if "weights_bytes" not in pred or "mean_heldout_refined_mse" not in pred:
        return None
    have = pred[pred["weights_bytes"].notna() & pred["mean_heldout_refined_mse"].notna()]
    if not len(have):
        return None
    best = have.loc[have["mean_heldout_refined_mse"].idxmin()]
    return {k: (None if pd.isna(v) else v) for k, v in best.to_dict().items()}


def _scale_floors(a, choice: dict, cal_dir: Path) -> None:
    """The formal prior's d_state distributions with the stored floors and with none (issue 18, item 6)."""
    from sdo.config import CalibrationConfig
    from sdo.data.dataset import MotionDataset
    from sdo.model.train import PredictorBundle
    from sdo.prior.build import build_prior
    from sdo.prior.calibrate import calibrate_dataset
    from sdo.prior.sanity import distribution_rows, perfect_tracker_distances, sanity_rows

    pre = a.store / choice["run"] / "artifacts" / "predictor.msgpack"
    bundle = PredictorBundle.from_bytes(pre.read_bytes(), where=str(pre))
    ds = MotionDataset.load(a.dataset)
    ccfg = json.loads((cal_dir / "config.json").read_text())
    roles = (ccfg.get("config") or {}).get("calibration") or {}
    base = CalibrationConfig(**{k: v for k, v in roles.items() if k in CalibrationConfig.model_fields})
    # the calibration run's own roles: re-resolve from its dataset input's results
    data_runs = [d for d, c in _runs(a.store, "dataset")]
    if data_runs:
        r = json.loads((data_runs[0] / "results.json").read_text()).get("roles")
        if r:
            ds = MotionDataset(ds.model_xml, ds.layout, ds.trajectories, {k: tuple(v) for k, v in r.items()})
    rows, dist = [], []
    for label, q, qd in (("floors", base.scale_floor_q, base.scale_floor_qd), ("no_floor", 0.0, 0.0)):
        cfg = base.model_copy(update={"scale_floor_q": q, "scale_floor_qd": qd})
        cal = calibrate_dataset(ds, bundle, cfg)
        for role in ("validation", "formal"):
            for name in ds.roles.get(role, ()):
                pr = build_prior(ds.trajectories[name], ds.layout, bundle, cal, name=name)
                _, dp, dh = perfect_tracker_distances(ds.trajectories[name], pr, ds.layout)
                for r in sanity_rows(choice["model"], name, role, dp, dh, cfg.sanity_tau_distance):
                    rows.append({"scales": label, "scale_floor_q": q, "scale_floor_qd": qd, **r})
                for r in distribution_rows(choice["model"], name, role, dp, dh):
                    dist.append({"scales": label, **r})
        # which state dimensions the floors lift, and by how much
        nq = int(ds.layout.nq)
        raw = np.concatenate([cal.state_std[:nq], cal.state_std[nq:]])
        lifted_q = int(np.sum(raw[:nq] < base.scale_floor_q)) if label == "no_floor" else None
        lifted_qd = int(np.sum(raw[nq:] < base.scale_floor_qd)) if label == "no_floor" else None
        if lifted_q is not None:
            for r in rows:
                if r["scales"] == "no_floor":
                    r["dims_below_floor_q"], r["dims_below_floor_qd"] = lifted_q, lifted_qd
    _csv(a.out, "scale_floors.csv", pd.DataFrame(rows))
    _csv(a.out, "scale_floors_dist.csv", pd.DataFrame(dist))


if __name__ == "__main__":
    sys.exit(main())
