"""``sdo-data``: list, check, plot and export the motion corpus.

  sdo-data list [--json]
  sdo-data check [--json] [-o CSV] [--dataset FILE]      (-o also writes the Markdown table next to it)
  sdo-data plot CLIP -o PNG [--frames N] [--dataset FILE]
  sdo-data export SPEC -o FILE | sdo-data export --default -o FILE

Errors exit with status 2 and one line on stderr.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml
from pydantic import ValidationError

from sdo.config import DatasetConfig
from sdo.data.build import build_dataset, default_dataset_config
from sdo.data.checks import check_dataset, summary, table_csv, table_markdown
from sdo.data.clips import load_collection_clips
from sdo.data.dataset import DatasetError, MotionDataset
from sdo.data.humanoid import build_humanoid_xml, layout_from_model, load_model
from sdo.data.reference import build_reference
from sdo.io import atomic_write


class CLIError(Exception):
    pass


def spec_dataset_config(path: str | Path):
    """The ``data:`` mapping of a spec's (first) ``kind: dataset`` stage, validated as a DatasetConfig.

    A spec holds either a single stage (top-level ``kind:``) or a ``stages:`` list of them."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise CLIError(f"{path}: cannot read spec ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise CLIError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if not isinstance(doc, dict):
        raise CLIError(f"{path}: a spec must be a mapping")
    if "stages" in doc:
        stages = doc["stages"]
        if not isinstance(stages, list):
            raise CLIError(f"{path}: 'stages' must be a list")
    elif "kind" in doc:
        stages = [doc]
    else:
        raise CLIError(f"{path}: a spec needs a top-level 'kind' or a 'stages' list")
    where = None
    for i, st in enumerate(stages):
        if isinstance(st, dict) and st.get("kind") == "dataset":
            where = (i, st)
            break
    if where is None:
        raise CLIError(f"{path}: no stage with kind: dataset")
    i, st = where
    data = st.get("data")
    if not isinstance(data, dict):
        raise CLIError(f"{path}: stages[{i}].data must be a mapping (the DatasetConfig)")
    try:
        return DatasetConfig.model_validate_json(json.dumps(data))
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(x) for x in e["loc"])
        raise CLIError(f"{path}: stages[{i}].data.{loc}: {e['msg']}") from exc


def _dataset(args):
    if getattr(args, "dataset", None):
        return MotionDataset.load(args.dataset)
    return build_dataset(default_dataset_config())


def cmd_list(args) -> int:
    cfg = default_dataset_config()
    clips = load_collection_clips(cfg.collections)
    model = load_model(build_humanoid_xml())
    layout = layout_from_model(model, cfg.rate_hz)
    refs = []
    for rc in cfg.references:
        r = build_reference(rc, clips, model, cfg.rate_hz)
        role = "formal" if rc.name in cfg.roles.formal or f"reference/{rc.name}" in cfg.roles.formal else "reference"
        refs.append({"name": rc.name, "role": role, "duration_s": round(r.trajectory.duration_s, 4),
                     "segments": list(r.segments), "blend_s": r.report["blend_s_used"],
                     "max_joint_step_rad": r.report["max_joint_step_rad"],
                     "source_max_joint_step_rad": r.report["source_max_joint_step_rad"]})
    out = {
        "clips": [{"name": c.name, "collection": c.collection, "duration_s": round(c.duration_s, 4),
                   "fps": round(c.fps, 3), "loop": c.loop, "frames": len(c.frames)} for c in clips.values()],
        "collections": sorted({c.collection for c in clips.values()}),
        "references": refs, "nq": layout.nq, "nv": layout.nv, "state_dim": layout.state_dim(),
        "rate_hz": layout.rate_hz,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for c in out["clips"]:
            print(f"{c['collection']}/{c['name']:<16} {c['duration_s']:6.3f} s  {c['fps']:6.2f} fps  "
                  f"{c['frames']:4d} frames  {'loop' if c['loop'] else ''}")
        for r in refs:
            print(f"reference/{r['name']} ({r['role']}): {r['duration_s']:.2f} s from {len(r['segments'])} segments")
        print(f"nq {out['nq']}  nv {out['nv']}  state_dim {out['state_dim']}")
    return 0


def cmd_check(args) -> int:
    rows = check_dataset(_dataset(args))
    if args.output:
        out = Path(args.output)
        atomic_write(out, table_csv(rows))
        atomic_write(out.with_suffix(".md"), "# sdo-data check\n\n" + table_markdown(rows)
                     + "\n```json\n" + json.dumps(summary(rows), indent=2) + "\n```\n")
    if args.json:
        print(json.dumps({"rows": rows, "summary": summary(rows)}, indent=2, default=str))
    else:
        print(table_markdown(rows))
        print(json.dumps(summary(rows)))
    return 0


def cmd_plot(args) -> int:
    from sdo.data.plot import plot_trajectory  # noqa: PLC0415 (matplotlib: only this command draws)

    ds = _dataset(args)
    key = args.clip
    if "/" in key:
        col, name = key.split("/", 1)
        hits = [t for t in ds.trajectories.values() if t.name == name and t.collection == col]
    else:
        hits = [t for t in ds.trajectories.values() if t.name == key]
    if not hits:
        avail = ", ".join(sorted(f"{t.collection}/{t.name}" for t in ds.trajectories.values()))
        raise CLIError(f"unknown clip {key!r}; available: {avail}")
    p = plot_trajectory(hits[0], ds.layout, ds.model_xml, args.output, n_frames=args.frames)
    print(p)
    return 0


def cmd_export(args) -> int:
    if args.default == bool(args.spec):
        raise CLIError("export needs exactly one of SPEC or --default")
    cfg = default_dataset_config() if args.default else spec_dataset_config(args.spec)
    try:
        ds = build_dataset(cfg)
    except DatasetError as exc:  # name the file and the field: "<spec>: data.roles.calibration: ..."
        where = args.spec if args.spec else "--default"
        msg = str(exc).strip().splitlines()[0]
        raise CLIError(f"{where}: data.{msg}" if msg.startswith("roles") else f"{where}: {msg}") from None
    sha = ds.save(args.output)
    print(json.dumps({"path": str(args.output), "sha256": sha, "trajectories": len(ds.trajectories),
                      "roles": {k: len(v) for k, v in ds.roles.items()}}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sdo-data", description="The sdo motion corpus.")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("list", help="clips, references and state size", description="Clips, references and state size.")
    s.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    s.set_defaults(fn=cmd_list)
    s = sub.add_parser("check", help="validate every trajectory", description="Validate every trajectory.")
    s.add_argument("--json", action="store_true", help="print the checks as JSON instead of a table")
    s.add_argument("-o", "--output", help="CSV file (a .md table is written beside it)")
    s.add_argument("--dataset", help="an exported dataset file instead of building from pybullet")
    s.set_defaults(fn=cmd_check)
    s = sub.add_parser("plot", help="film strip and joint-angle curves of one trajectory")
    s.add_argument("clip", help="a trajectory name, e.g. deepmimic/walk (see `sdo-data list`)")
    s.add_argument("-o", "--output", required=True, help="the PNG file to write")
    s.add_argument("--frames", type=int, default=10, help="frames in the film strip (default 10)")
    s.add_argument("--dataset", help="an exported dataset file instead of building from pybullet")
    s.set_defaults(fn=cmd_plot)
    s = sub.add_parser("export", help="write the resolved corpus to one portable file")
    s.add_argument("spec", nargs="?", help="a study spec whose dataset stage gives the roles (or --default)")
    s.add_argument("--default", action="store_true", help="use the default roles")
    s.add_argument("-o", "--output", required=True, help="the dataset file to write (.npz)")
    s.set_defaults(fn=cmd_export)
    return p



def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return int(exc.code or 0)
    try:
        return args.fn(args)
    except (CLIError, ValueError, OSError, KeyError, ValidationError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"sdo-data: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
