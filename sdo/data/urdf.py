"""A minimal URDF reader for the DeepMimic humanoid (``pybullet_data/humanoid/humanoid.urdf``).

Only what :mod:`sdo.data.humanoid` needs: links (mass, inertial origin, inertia, one collision shape)
and joints (type, parent, child, origin, axis, limits). Values are returned in the URDF's own units
and frame (4x lengths, y up); scaling and the change of frame are the model builder's job.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class URDFError(ValueError):
    """The URDF file is missing, unreadable, or lacks a field the model needs."""


@dataclass(frozen=True)
class Shape:
    kind: str  # "sphere" | "capsule" | "box"
    origin_xyz: np.ndarray  # (3,)
    origin_rpy: np.ndarray  # (3,)
    radius: float = 0.0
    length: float = 0.0  # capsule: cylinder length (pybullet convention, along the local z axis)
    size: np.ndarray | None = None  # box: full extents (3,)


@dataclass(frozen=True)
class Link:
    name: str
    mass: float
    com: np.ndarray  # inertial origin (3,)
    inertia: np.ndarray  # (ixx, iyy, izz)
    shape: Shape | None


@dataclass(frozen=True)
class Joint:
    name: str
    type: str  # "fixed" | "spherical" | "revolute"
    parent: str
    child: str
    origin_xyz: np.ndarray
    axis: np.ndarray | None
    lower: float | None
    upper: float | None


@dataclass(frozen=True)
class URDF:
    path: str
    links: dict[str, Link]
    joints: dict[str, Joint]  # keyed by child link name


def _vec(s: str | None, path: str, what: str) -> np.ndarray:
    if s is None:
        raise URDFError(f"{path}: {what} is missing")
    try:
        v = np.array([float(x) for x in s.split()], dtype=np.float64)
    except ValueError as exc:
        raise URDFError(f"{path}: {what} is not a list of numbers: {s!r}") from exc
    if v.shape != (3,):
        raise URDFError(f"{path}: {what} must have 3 numbers, got {s!r}")
    return v


def _float(el: ET.Element, key: str, path: str, what: str) -> float:
    val = el.get(key)
    if val is None:
        raise URDFError(f"{path}: {what} has no attribute {key!r}")
    return float(val)


def read_urdf(path: str | Path) -> URDF:
    """Parse ``path``; raise :class:`URDFError` naming the file and element on anything missing."""
    path = str(path)
    try:
        # pybullet's humanoid.urdf ends with a NUL byte: strip trailing NULs before parsing
        raw = Path(path).read_bytes().rstrip(b"\x00 \r\n\t")
        root = ET.fromstring(raw)
    except (OSError, ET.ParseError) as exc:
        raise URDFError(f"{path}: cannot read URDF ({exc})") from exc
    links: dict[str, Link] = {}
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise URDFError(f"{path}: a <link> has no name")
        inert = el.find("inertial")
        if inert is None:
            raise URDFError(f"{path}: link {name!r} has no <inertial>")
        mass_el = inert.find("mass")
        tens = inert.find("inertia")
        org = inert.find("origin")
        if mass_el is None or tens is None:
            raise URDFError(f"{path}: link {name!r} lacks <mass> or <inertia>")
        com = _vec(org.get("xyz") if org is not None else "0 0 0", path, f"link {name!r} inertial origin")
        inertia = np.array([_float(tens, k, path, f"link {name!r} inertia") for k in ("ixx", "iyy", "izz")])
        shape = None
        col = el.find("collision")
        if col is not None:
            corg = col.find("origin")
            xyz = _vec(corg.get("xyz", "0 0 0") if corg is not None else "0 0 0", path, f"link {name!r} collision origin")
            rpy = _vec(corg.get("rpy", "0 0 0") if corg is not None else "0 0 0", path, f"link {name!r} collision rpy")
            geo = col.find("geometry")
            if geo is None or len(geo) == 0:
                raise URDFError(f"{path}: link {name!r} collision has no geometry")
            g = geo[0]
            if g.tag == "sphere":
                shape = Shape("sphere", xyz, rpy, radius=_float(g, "radius", path, f"link {name!r} sphere"))
            elif g.tag == "capsule":
                shape = Shape("capsule", xyz, rpy, radius=_float(g, "radius", path, f"link {name!r} capsule"),
                              length=_float(g, "length", path, f"link {name!r} capsule"))
            elif g.tag == "box":
                shape = Shape("box", xyz, rpy, size=_vec(g.get("size"), path, f"link {name!r} box size"))
            else:
                raise URDFError(f"{path}: link {name!r} has unsupported collision geometry <{g.tag}>")
        links[name] = Link(name, _float(mass_el, "value", path, f"link {name!r} mass"), com, inertia, shape)
    joints: dict[str, Joint] = {}
    for el in root.findall("joint"):
        name, jtype = el.get("name"), el.get("type")
        par, chi, org = el.find("parent"), el.find("child"), el.find("origin")
        if not name or jtype is None or par is None or chi is None:
            raise URDFError(f"{path}: joint {name!r} lacks name, type, parent or child")
        axis_el, lim = el.find("axis"), el.find("limit")
        j = Joint(
            name=name, type=jtype, parent=par.get("link", ""), child=chi.get("link", ""),
            origin_xyz=_vec(org.get("xyz") if org is not None else "0 0 0", path, f"joint {name!r} origin"),
            axis=_vec(axis_el.get("xyz"), path, f"joint {name!r} axis") if axis_el is not None else None,
            lower=float(lim.get("lower")) if lim is not None and lim.get("lower") is not None else None,
            upper=float(lim.get("upper")) if lim is not None and lim.get("upper") is not None else None,
        )
        if j.parent not in links or j.child not in links:
            raise URDFError(f"{path}: joint {name!r} refers to an unknown link")
        joints[j.child] = j
    return URDF(path, links, joints)
