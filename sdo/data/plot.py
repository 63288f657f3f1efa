"""Film strips and joint-angle curves of a trajectory (matplotlib, Agg; no mujoco needed)."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from sdo.data.dataset import Layout, Trajectory
from sdo.io import atomic_write

CURVES = ("right_hip_y", "right_knee", "right_ankle_y", "left_hip_y", "left_knee", "chest_y",
          "right_shoulder_y", "right_elbow")
_SITE_BONES = (("neck", "head"), ("right_elbow", "right_hand"), ("left_elbow", "left_hand"),
               ("right_ankle", "right_foot"), ("left_ankle", "left_foot"))


def body_parents(model_xml: str) -> dict[str, str]:
    """``{body: parent body}`` from the MJCF nesting (world bodies map to "world")."""
    root = ET.fromstring(model_xml)
    out: dict[str, str] = {}

    def walk(el: ET.Element, parent: str) -> None:
        for b in el.findall("body"):
            out[b.get("name")] = parent
            walk(b, b.get("name"))

    walk(root.find("worldbody"), "world")
    return out


def _headings(tr: Trajectory) -> np.ndarray:
    q = tr.qpos[:, 3:7]
    w, x, y, z = q.T
    fx, fy = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)  # body X axis in world (x, y)
    up_z = 1 - 2 * (x * x + y * y)  # body Z axis's world z
    h = np.arctan2(fy, fx)
    if np.any(up_z < 0.3):  # goes upside down (flips, rolls): one fixed view for the whole clip
        h = np.full_like(h, h[0])
    return h


def plot_trajectory(tr: Trajectory, layout: Layout, model_xml: str, path: str | Path, n_frames: int = 10,
                    curves: tuple[str, ...] = CURVES, title: str | None = None) -> Path:
    import matplotlib  # noqa: PLC0415  local: matplotlib loads only when drawing

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  local: after matplotlib.use('Agg')

    parents = body_parents(model_xml)
    bodies = list(layout.body_names)
    sites = list(layout.site_names)
    idx = np.linspace(0, tr.frames - 1, n_frames).round().astype(int)
    head = _headings(tr)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(max(10, 1.3 * n_frames), 7.5),
                                  gridspec_kw={"height_ratios": [1.2, 1]})
    spacing = 1.0
    for k, t in enumerate(idx):
        c, s = np.cos(-head[t]), np.sin(-head[t])
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        ref = tr.qpos[t, :3] * np.array([1, 1, 0])

        def xy(p: np.ndarray) -> tuple[float, float]:
            v = rot @ (p - ref)
            return v[0] + k * spacing, v[2]

        for b, par in parents.items():
            if par == "world":
                continue
            (x0, z0), (x1, z1) = xy(tr.xpos[t, bodies.index(par)]), xy(tr.xpos[t, bodies.index(b)])
            col = "tab:red" if b.startswith("right") else ("tab:blue" if b.startswith("left") else "k")
            ax.plot([x0, x1], [z0, z1], color=col, lw=2)
        for b, st in _SITE_BONES:
            (x0, z0), (x1, z1) = xy(tr.xpos[t, bodies.index(b)]), xy(tr.site_xpos[t, sites.index(st)])
            col = "tab:red" if b.startswith("right") else ("tab:blue" if b.startswith("left") else "k")
            ax.plot([x0, x1], [z0, z1], color=col, lw=2)
        hx, hz = xy(tr.site_xpos[t, sites.index("head")])
        ax.add_patch(plt.Circle((hx, hz), 0.09, fill=False, color="k", lw=1.5))
        ax.text(k * spacing, -0.12, f"{t / tr.rate_hz:.2f}s", ha="center", fontsize=8)
    ax.axhline(0, color="0.5", lw=1)
    ax.set_aspect("equal")
    ax.set_xlim(-0.7, (n_frames - 1) * spacing + 0.7)
    ax.set_ylim(-0.2, max(2.0, float(tr.xpos[:, 1:, 2].max()) + 0.2))
    ax.set_yticks([0, 0.5, 1.0, 1.5])
    ax.set_xticks([])
    ax.set_title(title or f"{tr.collection}/{tr.name}: {tr.duration_s:.2f} s, {tr.frames} frames at "
                 f"{tr.rate_hz:g} Hz (side view in the body's heading; red = right, blue = left)")
    t_axis = np.arange(tr.frames) / tr.rate_hz
    for cname in curves:
        if cname in layout.joint_names:
            ax2.plot(t_axis, tr.qpos[:, 7 + layout.joint_names.index(cname)], label=cname, lw=1.2)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("hinge angle (rad)")
    ax2.legend(ncol=4, fontsize=8, loc="upper right")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, dpi=90, format="png"), suffix=".png")
    finally:
        plt.close(fig)
    return path
