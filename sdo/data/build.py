"""Building the corpus: pybullet's DeepMimic clips (or an exported file, or adapters) on our humanoid,
the composed references, and the four data roles resolved and separated (Sec. 3.6, 4.2).

The types and the file format are ``sdo.data.dataset`` (numpy only); this module needs scipy and, to
read the clips, pybullet_data.
"""
from __future__ import annotations

import fnmatch

from sdo.config import DatasetConfig, RolesConfig
from sdo.data import adapters
from sdo.data.clips import load_collection_clips
from sdo.data.dataset import DatasetError, MotionDataset, Trajectory
from sdo.data.humanoid import build_humanoid_xml, layout_from_model, load_model
from sdo.data.kinematics import clip_trajectory
from sdo.data.reference import build_reference
from sdo.study import ROLES


# ---------------------------------------------------------------------------------- role resolution
def resolve_pattern(pattern: str, trajectories: dict[str, Trajectory]) -> list[str]:
    """``collection/clip`` or ``collection/*`` (glob on the clip name), or a bare trajectory name."""
    if "/" in pattern:
        col, pat = pattern.split("/", 1)
        hits = [n for n, t in trajectories.items() if fnmatch.fnmatchcase(t.collection, col)
                and fnmatch.fnmatchcase(n, pat)]
    else:
        hits = [n for n in trajectories if fnmatch.fnmatchcase(n, pattern)]
    return sorted(hits)


def _group(name: str) -> str:
    """A mirrored copy ``<name>_mirror`` is the same clip as its source for role separation."""
    return name[: -len("_mirror")] if name.endswith("_mirror") else name


def formal_sources(formal: tuple[str, ...], references, trajectories: dict[str, Trajectory]) -> dict[str, str]:
    """The corpus clips the formal references are composed from: ``{clip: reference}``.

    ``references``: the ``ReferenceConfig`` list that built the composed references (their
    ``segments``); a formal trajectory that is not a composed reference is its own source."""
    by_name = {r.name: r for r in (references or ())}
    out: dict[str, str] = {}
    for ref in formal:
        if ref in by_name:
            for seg in by_name[ref].segments:
                for clip in resolve_pattern(seg, trajectories):
                    out.setdefault(clip, ref)
        else:
            out.setdefault(ref, ref)
    return out


def resolve_roles(roles_cfg, trajectories: dict[str, Trajectory], references=None) -> dict[str, tuple[str, ...]]:
    """Resolve a ``RolesConfig`` against the trajectories; unknown names and disallowed overlaps are errors.

    Separation (Sec. 3.6, Sec. 4.2, Table 3): no two roles share a clip (a mirrored copy counts as its
    source) unless ``allow_overlap`` lists the pair. With ``references`` (the ``ReferenceConfig`` list)
    the formal role also stands for the clips its composed references are built from, so the
    calibration subset shares no clip with the formal reference's clips and the validation subset
    none with either -- unless ``allow_overlap`` lists ``[calibration, formal]`` / ``[validation, formal]``.
    """
    out: dict[str, tuple[str, ...]] = {}
    known = sorted(f"{t.collection}/{n}" for n, t in trajectories.items())
    for role in ROLES:
        names: list[str] = []
        for pat in getattr(roles_cfg, role):
            hits = resolve_pattern(pat, trajectories)
            if not hits:
                raise DatasetError(f"roles.{role}: {pat!r} matches no clip; available: {', '.join(known)}")
            names += [h for h in hits if h not in names]
        out[role] = tuple(names)
    allowed = {frozenset(p) for p in roles_cfg.allow_overlap}
    for p in roles_cfg.allow_overlap:
        for r in p:
            if r not in ROLES:
                raise DatasetError(f"roles.allow_overlap: unknown role {r!r}; roles are {list(ROLES)}")
    for i, a in enumerate(ROLES):
        for b in ROLES[i + 1:]:
            gb = {_group(n) for n in out[b]}
            common = sorted(n for n in out[a] if _group(n) in gb)
            if common and frozenset((a, b)) not in allowed:
                raise DatasetError(f"roles: clip {common[0]!r} is in both {a!r} and {b!r} "
                                   f"({len(common)} shared); add [{a!r}, {b!r}] to roles.allow_overlap to allow it")
    if references is not None:
        src = formal_sources(out["formal"], references, trajectories)
        src_groups = {_group(n): ref for n, ref in src.items()}
        for role in ("calibration", "validation"):
            common = [n for n in out[role] if _group(n) in src_groups]
            if common and frozenset((role, "formal")) not in allowed:
                raise DatasetError(
                    f"roles.{role}: clip {common[0]!r} is a source clip of the formal reference "
                    f"{src_groups[_group(common[0])]!r} ({len(common)} shared); the {role} subset must share no clip "
                    f"with the formal reference (Sec. 3.6, 4.2); add [{role}, formal] to roles.allow_overlap to allow it")
    return out


# ------------------------------------------------------------------------------------------ building
def default_dataset_config() -> DatasetConfig:
    """The default roles, separated as the paper separates them (Sec. 3.6, 4.2, Table 3; issue 18):

    * formal: the composed ``walk_turn`` reference, built from the five walker clips;
    * calibration: ``deepmimic/walk`` -- expert walking that is *not* a source of the formal reference
      ("fixed expert statistics rather than statistics refitted on the formal target");
    * validation: ``deepmimic/run`` -- shares no clip with calibration or the formal reference;
    * pretrain: every other clip (13 DeepMimic clips and the walker clips). Neither calibration nor
      validation is pretrained on, so both are never-seen clips for the forecast baselines.
    """
    pretrain = [f"deepmimic/{c}" for c in ("backflip", "cartwheel", "crawl", "dance_a", "dance_b",
                                           "getup_facedown", "getup_faceup", "jump", "kick", "punch",
                                           "roll", "spin", "spinkick")] + ["walker/*"]
    return DatasetConfig(roles=RolesConfig(
        pretrain=pretrain, calibration=["deepmimic/walk"], validation=["deepmimic/run"],
        formal=["walk_turn"], allow_overlap=[]))


def build_dataset(cfg: DatasetConfig) -> MotionDataset:
    """Build the corpus from pybullet's data directory per a ``DatasetConfig`` (or load ``cfg.from_file``)."""
    if cfg.from_file:
        ds = MotionDataset.load(cfg.from_file)
        roles = resolve_roles(cfg.roles, ds.trajectories, cfg.references)
        return MotionDataset(ds.model_xml, ds.layout, ds.trajectories, roles)
    xml = build_humanoid_xml()
    model = load_model(xml)
    layout = layout_from_model(model, cfg.rate_hz)
    raw = load_collection_clips(cfg.collections)
    trajs: dict[str, Trajectory] = {}

    def add(t: Trajectory, where: str) -> None:
        if t.name in trajs:
            o = trajs[t.name]
            raise DatasetError(f"{where}: trajectory name {t.name!r} already used by {o.collection}/{o.name}")
        trajs[t.name] = t

    for key, clip in raw.items():
        for mirror in ((False, True) if cfg.mirror else (False,)):
            add(clip_trajectory(clip, model, cfg.rate_hz, mirror=mirror, loop_cycles=cfg.loop_cycles), key)
    for i, src in enumerate(cfg.adapters):
        for t in adapters.read_source(src, layout, model):
            add(t, f"adapters[{i}] ({src.path})")
    for ref in cfg.references:
        add(build_reference(ref, raw, model, cfg.rate_hz).trajectory, f"references ({ref.name})")
    return MotionDataset(xml, layout, trajs, resolve_roles(cfg.roles, trajs, cfg.references))
