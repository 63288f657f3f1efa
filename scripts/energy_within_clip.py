"""Within-clip energy-error association at horizon 1, from a calibration run's stored priors.

    python scripts/energy_within_clip.py --store /tmp/gpu3/runs --dataset data/dataset.npz [--out FILE.csv]

The calibration stage's Spearman table (Sec. 4.5, Fig. 4) pools the windows of all validation clips,
so a clip that is both harder to predict and further from the calibration statistics (``run`` vs
``walk``) can make energy and error look associated even if, inside each clip, they are not. The
predictor weights needed to recompute every horizon stay on the GPU machine, but the stage also stores
the trajectory-bound prior of each validation clip (Algorithm 1): for every frame t >= 3 the refined
first future frame predicted from frames t-3..t-1, with E_lat and E_ref. That is the horizon-1
prediction at every frame, so the horizon-1 association can be split by clip here, on any machine.

For each clip and for all clips pooled, Spearman's rho of E_SDO (= E_lat + lambda_ref E_ref, Eq. 4),
E_lat and E_ref against the composite error of the prior's target vs the reference state at t (the
error of ``sdo.prior.analysis``), over the valid frames, with a percentile CI from the stage's
moving-block bootstrap (blocks of ``bootstrap_block`` frames, the horizon M when 0, stratified by clip); ``--windows``
keeps only the frames that start a full analysis window (those with 30 future frames after them, as
in the stage's table), which makes the pooled row equal to its horizon-1 row (same bootstrap resamples
and seed as the calibration run's config unless given). The blocks keep the serial correlation of
neighbouring frames inside a resample, so the CIs are not the too-narrow per-frame ones.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _calibration_run(store: Path, key: str | None) -> Path:
    runs = []
    for d in sorted(store.iterdir()):
        cfg = d / "config.json"
        if not cfg.is_file():
            continue
        c = json.loads(cfg.read_text())
        st = json.loads((d / "status.json").read_text()) if (d / "status.json").is_file() else {}
        if c.get("kind") == "calibration" and st.get("status") == "done" and (key is None or d.name.startswith(key)):
            runs.append((st.get("finished", 0.0), d))
    if not runs:
        raise SystemExit(f"error: --store {store}: no finished calibration run{' ' + key if key else ''}")
    return max(runs)[1]  # the newest


def main(argv=None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True, help="run store holding a finished calibration run")
    ap.add_argument("--run", default=None, help="calibration run key (prefix); default the newest finished one")
    ap.add_argument("--dataset", type=Path, default=None,
                    help="the dataset file the study used (default: the calibration run's data input, if stored)")
    ap.add_argument("--lambda-ref", type=float, default=2.0, help="lambda_ref of E_SDO (Eq. 23's 2.0)")
    ap.add_argument("--windows", action="store_true", help="only frames that start a full analysis window")
    ap.add_argument("--n-boot", type=int, default=None, help="default: the calibration run's bootstrap_resamples")
    ap.add_argument("--seed", type=int, default=None, help="default: the calibration run's bootstrap_seed")
    ap.add_argument("--out", type=Path, default=None, help="CSV to write (atomically)")
    args = ap.parse_args(argv)

    from analysis.tables import atomic_write_text
    from sdo.data.dataset import MotionDataset
    from sdo.prior.analysis import composite_error, spearman_table
    from sdo.study import prior_filename

    run = _calibration_run(args.store, args.run)
    ccfg = json.loads((run / "config.json").read_text())
    cal = ccfg["config"]["calibration"]
    n_boot = args.n_boot if args.n_boot is not None else int(cal["bootstrap_resamples"])
    seed = args.seed if args.seed is not None else int(cal["bootstrap_seed"])
    pred_run = args.store / ccfg["inputs"]["predictor"][0]
    model = json.loads((pred_run / "config.json").read_text())["config"]["model"]
    n_hist, n_fut = int(model["n_hist"]), int(model["n_fut"])
    block = int(cal.get("bootstrap_block") or 0) or n_fut  # the stage's moving-block bootstrap (block M when 0)
    dataset = args.dataset or args.store / ccfg["inputs"]["data"][0] / "artifacts" / "dataset.npz"
    if not Path(dataset).is_file():
        raise SystemExit(f"error: --dataset: {dataset} does not exist (give the study's dataset file)")
    ds = MotionDataset.load(dataset)
    lay = ds.layout
    nq = int(lay.nq)
    qb = set(np.asarray(lay.quat_blocks, int).ravel().tolist())
    pos_idx = [i for i in range(nq) if i not in qb]
    per_clip = {}
    for name in ds.roles.get("validation", ()):
        f = run / "artifacts" / prior_filename(name)
        if not f.is_file():
            raise SystemExit(f"error: {f}: no stored prior for validation clip {name!r}")
        p = np.load(f, allow_pickle=False)
        tr = ds.trajectories[name]
        T = tr.qpos.shape[0]
        keep = np.asarray(p["valid"], bool).copy()
        keep[:n_hist] = False
        if args.windows:  # frame t is horizon 1 of the window whose history ends at t-1; it needs t+n_fut-1
            keep &= np.arange(T) + n_fut - 1 <= T - 1
        idx = np.flatnonzero(keep)
        pred = np.concatenate([p["target_qpos"], p["target_qvel"]], axis=1)[idx]
        true = np.concatenate([tr.qpos, tr.qvel], axis=1)[idx]
        err = composite_error(pred, true, nq, lay.quat_blocks, pos_idx, p["s_q"], p["s_qd"])
        e_lat, e_ref = np.asarray(p["E_lat"])[idx], np.asarray(p["E_ref"])[idx]
        per_clip[name] = ({"E_SDO": e_lat + args.lambda_ref * e_ref, "E_lat": e_lat, "E_ref": e_ref}, err)
    rows = []
    groups = list(per_clip.items())
    pooled = ({k: np.concatenate([v[0][k] for _, v in groups]) for k in ("E_SDO", "E_lat", "E_ref")},
              np.concatenate([v[1] for _, v in groups]))
    labels = np.asarray([name for name, (_, err) in groups for _ in range(len(err))], dtype=object)
    for clip, (en, err) in groups + [("pooled", pooled)]:
        g = labels if clip == "pooled" else labels[labels == clip]
        t = spearman_table(en, {1: err}, n_boot, seed, groups=g, block=block)
        t.insert(0, "clip", clip)
        t["mean_error"] = float(np.mean(err))
        rows.append(t)
    out = pd.concat(rows, ignore_index=True)
    print(f"calibration run {run.name}; {'analysis-window frames' if args.windows else 'all valid frames'}")
    print(out.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if args.out:
        atomic_write_text(args.out, out.to_csv(index=False))
        print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
