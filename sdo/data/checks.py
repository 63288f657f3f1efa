"""Per-clip validation of the corpus: feet at stance, penetration, joint limits, velocity outliers,
and a kinematic replay in MuJoCo (set qpos, ``mj_kinematics``, compare with the stored FK)."""
from __future__ import annotations

import csv
import io

import mujoco
import numpy as np

from sdo.data.dataset import Layout, Trajectory
from sdo.data.humanoid import load_model
from sdo.data.kinematics import forward_kinematics

STANCE_HEIGHT = 0.05  # m: a foot whose sole site is lower than this is "in contact" (stance)
PENETRATION = -0.01  # m
HINGE_VEL_CAP = 30.0  # rad/s: above this a hinge velocity is an outlier whatever the clip
ROOT_LIN_CAP = 10.0  # m/s
ROOT_ANG_CAP = 25.0  # rad/s
MAD_K = 10.0
MIN_THRESHOLD = 10.0  # the robust threshold is never below this (rad/s or m/s)

COLUMNS = ("name", "collection", "frames", "duration_s", "stance_frac", "stance_foot_z_median",
           "stance_foot_z_max", "stance_slip_median", "min_body_z", "penetration", "limit_violations", "limit_excess_rad",
           "vel_outlier_frames", "max_hinge_vel", "replay_max_err", "ok")


def check_trajectory(tr: Trajectory, model, layout: Layout) -> dict:
    sites = list(layout.site_names)
    feet = [sites.index("right_foot"), sites.index("left_foot")]
    fz = tr.site_xpos[:, feet, 2]
    fv = np.linalg.norm(tr.site_cvel[:, feet, 3:5], axis=2)
    contact = fz < STANCE_HEIGHT
    stance_frames = contact.any(axis=1)
    stance_z = np.where(contact, fz, np.inf).min(axis=1)[stance_frames]
    slip = fv[contact]  # horizontal speed of feet in contact (foot skating in the source data)
    fk = forward_kinematics(model, tr.qpos)
    min_z = float(fk.geom_low.min())
    # joint limits (hinges only; the model's ranges)
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    h = tr.qpos[:, 7:]
    excess = np.maximum(lo - h, 0) + np.maximum(h - hi, 0)
    # velocity outliers: robust per-dimension threshold and physical caps
    a = np.abs(tr.qvel)
    med = np.median(a, axis=0)
    mad = np.median(np.abs(a - med), axis=0)
    thr = np.maximum(med + MAD_K * mad, MIN_THRESHOLD)
    cap = np.r_[np.full(3, ROOT_LIN_CAP), np.full(3, ROOT_ANG_CAP), np.full(layout.nv - 6, HINGE_VEL_CAP)]
    outlier = ((a > thr) | (a > cap)).any(axis=1)
    # replay: MuJoCo's own FK on the stored qpos vs stored FK
    d = mujoco.MjData(model)
    err = 0.0
    for t in range(tr.frames):
        d.qpos[:] = tr.qpos[t]
        mujoco.mj_kinematics(model, d)
        dq = np.abs(np.abs(np.sum(d.xquat * tr.xquat[t], axis=1)) - 1.0).max()  # sign-free quaternion error
        err = max(err, float(np.abs(d.xpos - tr.xpos[t]).max()), float(np.abs(d.site_xpos - tr.site_xpos[t]).max()),
                  float(np.abs(d.site_xmat - tr.site_xmat[t]).max()), float(dq))
    row = {
        "name": tr.name, "collection": tr.collection, "frames": tr.frames, "duration_s": round(tr.duration_s, 3),
        "stance_frac": round(float(stance_frames.mean()), 3),
        "stance_foot_z_median": round(float(np.median(stance_z)), 4) if stance_z.size else float("nan"),
        "stance_foot_z_max": round(float(stance_z.max()), 4) if stance_z.size else float("nan"),
        "stance_slip_median": round(float(np.median(slip)), 3) if slip.size else float("nan"),
        "min_body_z": round(min_z, 4), "penetration": bool(min_z < PENETRATION),
        "limit_violations": int((excess > 0).sum()), "limit_excess_rad": round(float(excess.max()), 4),
        "vel_outlier_frames": int(outlier.sum()), "max_hinge_vel": round(float(a[:, 6:].max()), 2),
        "replay_max_err": float(f"{err:.3g}"),
    }
    row["ok"] = bool(not row["penetration"] and row["limit_violations"] == 0 and err < 1e-6)
    return row


def check_dataset(ds, model=None) -> list[dict]:
    model = model if model is not None else load_model(ds.model_xml)
    return [check_trajectory(ds.trajectories[n], model, ds.layout) for n in ds.trajectories]


def table_markdown(rows: list[dict]) -> str:
    head = "| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS) + "\n"
    return head + "".join("| " + " | ".join(str(r[c]) for c in COLUMNS) + " |\n" for r in rows)


def table_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: r[c] for c in COLUMNS})
    return buf.getvalue()


def summary(rows: list[dict]) -> dict:
    return {
        "trajectories": len(rows), "ok": sum(r["ok"] for r in rows),
        "penetrating": [r["name"] for r in rows if r["penetration"]],
        "limit_violations": sum(r["limit_violations"] for r in rows),
        "with_velocity_outliers": {r["name"]: r["vel_outlier_frames"] for r in rows if r["vel_outlier_frames"]},
        "replay_max_err": max(r["replay_max_err"] for r in rows),
    }
