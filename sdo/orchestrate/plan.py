"""Plan: expand a study's stages into runs (stage x condition x params x seed) and their DAG.

Run identity. ``run_key`` = first 16 hex digits of sha256 over the canonical JSON of::

    {kind, config (the run's resolved config, defaults filled in), condition, params (swept values),
     seed, code_version, inputs}

where ``inputs`` maps each input name to what the run consumes:

* an upstream stage: the sorted run keys of that stage's runs. Run keys are content hashes of
  everything that decides those results, so downstream keys are known at plan time (we do NOT wait
  for upstream outputs to hash them);
* ``lock`` (a validation stage): the sha256 of the locked SDO values in its lock file; until the
  lock file exists the downstream runs are ``waiting`` with key ``None`` (printed ``?``), because
  their config (the SDO values) is not known yet;
* ``artifact:path``: the file's sha256.

Validation stages sweep a coarse grid; each refine round is a finer grid around the best cell of
the previous round and is expanded only once that round is finished (until then its runs are shown
``waiting`` with key ``?``). A stage whose lock file exists is ``frozen``: it runs nothing.

``code_version`` = sha256 over the sorted relative paths and contents of every ``sdo/**/*.py``
(no git needed; the GPU machine has no .git).

Integrity. A run whose files fail the store's checks (``RunDir.problems``) is planned ``todo`` with
the problem in its note (it is redone from scratch); a finished run that recorded the results hash of
its upstream runs (``inputs.json``) is redone when an upstream run's results changed since (e.g. it
was corrupt and has been redone with other numbers); the check is made once that run is done again.

Lock freshness. Every run also gets a ``basis``: its identity without ``code_version``, with its
upstream runs named by their bases. A lock file records the hash of the bases of the first round of
runs it was chosen from; when the current spec would sweep other runs (grid, seeds, settings or an
upstream changed) the stage's ``lock_stale`` says so and the driver refuses unless ``--reuse-lock``.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import subprocess
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from functools import lru_cache
from pathlib import Path
from typing import Any

from sdo.data.clips import discover_clips
from sdo.study import ROLES, SWEPT, resolve_sdo

from .spec import (DatasetStage, SpecError, StageSpec, Study, _ControlStage, canonical_json, display_path,
                   sha256_json)
from .store import RunStore, StoreError, atomic_write_json, now, read_json, read_json_checked, sha256_file

SDO_ROOT = Path(__file__).resolve().parents[1]

RUNNABLE = ("todo", "partial")
CORRUPT_NOTE = "corrupt: "
STALE_NOTE = "inputs changed: "
FINISHED = ("done", "failed")


@lru_cache(maxsize=None)
def _code_version(root: str) -> str:
    h = hashlib.sha256()
    base = Path(root)
    for p in sorted(base.rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        h.update(p.relative_to(base).as_posix().encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    return h.hexdigest()


def code_version() -> str:
    """sha256 of the sdo sources. ``SDO_CODE_VERSION`` pins it (tests in a tree that others edit)."""
    return os.environ.get("SDO_CODE_VERSION") or _code_version(str(SDO_ROOT))


@lru_cache(maxsize=None)
def git_sha() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(SDO_ROOT), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def run_key(identity: dict) -> str:
    return sha256_json(identity)[:16]


def _r(x: float) -> float:
    """Round swept values to 12 significant digits so refined grids hash stably."""
    return float(f"{x:.12g}")


def refine_axis(values: list[float], best: float, points: int, shrink: float) -> list[float]:
    """A finer axis around ``best``: ``points`` evenly spaced values over best +- shrink*gap, where
    gap is the larger spacing to best's neighbours on the previous axis, clipped to that axis' range.
    An axis with one value stays fixed."""
    vals = sorted(set(values))
    if len(vals) == 1:
        return [vals[0]]
    i = vals.index(best)
    gaps = [vals[i] - vals[i - 1]] if i > 0 else []
    gaps += [vals[i + 1] - vals[i]] if i + 1 < len(vals) else []
    half = shrink * max(gaps)
    lo, hi = max(vals[0], best - half), min(vals[-1], best + half)
    return sorted({_r(lo + (hi - lo) * k / (points - 1)) for k in range(points)} | {_r(best)})


@dataclass
class PlannedRun:
    key: str | None
    stage: str
    kind: str
    condition: str
    seed: int
    params: dict
    status: str  # done | partial | todo | waiting | failed | blocked
    resources: dict
    round: int | None = None
    config: dict = field(default_factory=dict)
    identity: dict = field(default_factory=dict)
    deps: list[str] = field(default_factory=list)  # upstream run keys
    inputs: dict = field(default_factory=dict)  # name -> {"runs": [keys]} | {"path": str}
    note: str = ""
    basis: str = ""  # identity without code_version (see the module doc: lock freshness)

    @property
    def redo(self) -> bool:
        """A run whose stored directory must be set aside before it runs (corrupt or stale)."""
        return self.note.startswith((CORRUPT_NOTE, STALE_NOTE))

    def row(self) -> dict:
        return {
            "key": self.key, "stage": self.stage, "kind": self.kind, "condition": self.condition,
            "seed": self.seed, "params": self.params, "round": self.round, "status": self.status,
            "resources": self.resources, "note": self.note,
        }


@dataclass
class StagePlan:
    name: str
    kind: str
    spec: StageSpec
    runs: list[PlannedRun]
    status: str  # done | frozen | partial | todo | waiting | failed
    lock_path: Path | None = None
    lock: dict | None = None  # the lock file's content (frozen or finished validation)
    candidates: list[dict] | None = None  # validation: per-cell table once every round is finished
    ready_to_lock: bool = False
    basis: str | None = None  # validation: hash of the bases of its first-round runs
    lock_stale: str | None = None  # validation: why its lock file does not fit the current spec


@dataclass
class Plan:
    study: Study
    store: RunStore
    code_version: str
    stages: dict[str, StagePlan]

    @property
    def runs(self) -> list[PlannedRun]:
        return [r for s in self.stages.values() for r in s.runs]

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.runs:
            out[r.status] = out.get(r.status, 0) + 1
        return out

    def runnable(self) -> list[PlannedRun]:
        return [r for r in self.runs if r.status in RUNNABLE]

    def tasks(self) -> list[list[PlannedRun]]:
        """Runnable runs grouped by stage (and round) into chunks of the stage's ``group_size``.

        Runs are ordered seed first, so the conditions of one seed (the arms of a paired comparison)
        land in the same task whenever ``group_size`` holds them: one vmapped program on one machine.
        A seed's result moves by several points between GPU models (reports/formal_20m/crosscheck_diagnostic_formal.json), which a pair
        split across two machines would add to the paired difference."""
        out = []
        for sp in self.stages.values():
            ready = [r for r in sp.runs if r.status in RUNNABLE]
            size = sp.spec.model.resources.group_size
            ready.sort(key=lambda r: (r.round or 0, r.seed, r.condition, canonical_json(r.params)))
            by_round: dict[Any, list[PlannedRun]] = {}
            for r in ready:
                by_round.setdefault(r.round, []).append(r)
            for rs in by_round.values():
                out += [rs[i:i + size] for i in range(0, len(rs), size)]
        return out

    def to_json(self) -> dict:
        return {
            "study": self.study.name,
            "spec": str(self.study.file),
            "spec_hash": self.study.spec_hash(),
            "code_version": self.code_version,
            "store": str(self.store.root),
            "stages": [
                {"name": s.name, "kind": s.kind, "status": s.status,
                 "lock_file": str(s.lock_path) if s.lock_path else None, "runs": len(s.runs)}
                for s in self.stages.values()
            ],
            "runs": [r.row() for r in self.runs],
            "counts": self.counts(),
        }


def read_lock(path: Path) -> dict | None:
    try:
        lock = read_json_checked(path, kind=None) if path.is_file() else None
    except StoreError as e:
        raise ValueError(f"lock file {e}") from None
    if lock is None:
        return None
    if not isinstance(lock, dict) or not all(k in lock.get("locked", {}) for k in SWEPT):
        raise ValueError(f"{path}: lock file has no 'locked' values for {', '.join(SWEPT)}")
    return lock


def lock_hash(lock: dict) -> str:
    return sha256_json({k: lock["locked"][k] for k in SWEPT})


class _Memo:
    """Per-plan memo of run states and results hashes (a plan reads each run directory once)."""

    def __init__(self, store: RunStore):
        self.store = store
        self.states: dict[str, str] = {}
        self.hashes: dict[str, str | None] = {}

    def state(self, key: str) -> str:
        if key not in self.states:
            self.states[key] = self.store.run(key).state()
        return self.states[key]

    def results_hash(self, key: str) -> str | None:
        if key not in self.hashes:
            try:
                self.hashes[key] = self.store.run(key).results_hash() if self.state(key) == "done" else None
            except (OSError, StoreError):
                self.hashes[key] = None
        return self.hashes[key]


def _status(memo: _Memo, key: str, deps_state: str) -> tuple[str, str]:
    """(status, note) of a planned run from its store state and its inputs' state."""
    st = memo.state(key)
    note = ""
    if st == "corrupt":
        probs = memo.store.run(key).problems()
        note = CORRUPT_NOTE + (probs[0] if probs else "failed its checks") + " (redone)"
        st = "todo"
    elif st == "done":
        consumed = memo.store.run(key).consumed() or {}
        for dep, h in sorted(consumed.items()):
            try:
                now_h = memo.results_hash(dep)
            except StoreError:
                now_h = None
            if now_h == h or now_h is None:  # None: the input is being redone; compared once it is done
                continue
            note = STALE_NOTE + f"input run {dep} has other results than when this run read it (redone)"
            st = "todo"
            break
        else:
            return "done", ""
    if st == "failed":
        return st, note
    if deps_state == "blocked":
        return "blocked", note
    if deps_state != "done":
        return "waiting", note
    return st, note


def _basis(ident: dict, inputs_basis: dict) -> str:
    return run_key({**{k: v for k, v in ident.items() if k != "code_version"}, "inputs": inputs_basis})


def _cell_table(store: RunStore, runs: list[PlannedRun]) -> list[dict]:
    """Validation cells: mean/std of results['eval_return'] over seeds (failed seeds noted)."""
    cells: dict[str, dict] = {}
    for r in runs:
        c = cells.setdefault(canonical_json(r.params), {
            **r.params, "round": r.round, "returns": [], "seeds": [], "failed": 0, "runs": []})
        c["runs"].append({"key": r.key, "seed": r.seed, "status": r.status})
        if r.status == "done":
            res = store.run(r.key).results() or {}
            if "eval_return" not in res:
                raise ValueError(f"validation run {r.key} results.json has no 'eval_return'")
            c["returns"].append(float(res["eval_return"]))
            c["seeds"].append(r.seed)
        elif r.status == "failed":
            c["failed"] += 1
    table = []
    for c in cells.values():
        n = len(c["returns"])
        mean = sum(c["returns"]) / n if n else None
        std = math.sqrt(sum((x - mean) ** 2 for x in c["returns"]) / (n - 1)) if n > 1 else (0.0 if n else None)
        table.append({**{k: c[k] for k in (*SWEPT, "round", "seeds", "failed", "runs")},
                      "mean_eval_return": mean, "std_eval_return": std, "n": n,
                      "eligible": n > 0 and c["failed"] == 0})
    return table


def select_best(table: list[dict]) -> dict | None:
    """Selection rule 'max_mean_eval_return' (ties: the earlier cell in grid order)."""
    best = None
    for c in table:
        if c["eligible"] and (best is None or c["mean_eval_return"] > best["mean_eval_return"]):
            best = c
    return best


@lru_cache(maxsize=8)
def _corpus(collections: tuple[str, ...]) -> dict[str, str] | None:
    """``{clip name: collection}`` of the pybullet corpus (None where it cannot be listed here)."""
    try:
        return {k.split("/", 1)[1]: k.split("/", 1)[0] for k in discover_clips(collections)}
    except Exception:  # noqa: BLE001 - no pybullet_data, unknown collection: the dataset stage says so
        return None


def _catalogue(cfg) -> dict[str, str] | None:
    """Trajectory names a DatasetConfig will hold -> collection (None: not known before it runs)."""
    if cfg.from_file or cfg.adapters:
        return None
    clips = _corpus(tuple(cfg.collections))
    if clips is None:
        return None
    out = dict(clips)
    if cfg.mirror:
        out.update({f"{n}_mirror": c for n, c in clips.items()})
    out.update({r.name: "reference" for r in cfg.references})
    return out


def check_names(study: Study, names: list[str]) -> None:
    """Clip and reference names of the planned stages against the corpus catalogue, before anything
    runs (the dataset stage would otherwise find them only when reached). SpecError names the field."""
    cats: dict[str, dict | None] = {}
    for name in names:
        spec = study.stages[name]
        m = spec.model
        if isinstance(m, DatasetStage):
            cat = cats[name] = _catalogue(m.data)
            clips = _corpus(tuple(m.data.collections))
            if clips is not None and not (m.data.from_file or m.data.adapters):
                for i, ref in enumerate(m.data.references):
                    for j, seg in enumerate(ref.segments):
                        col, _, clip = seg.partition("/")
                        if clips.get(clip) != col:
                            raise SpecError(spec.file, spec.where(f"data.references[{i}].segments[{j}]"),
                                            f"unknown clip '{seg}' (the corpus has {len(clips)} clips of "
                                            f"{', '.join(m.data.collections)}; `sdo-data list` shows them)")
            if cat is None:
                continue
            for role in ROLES:
                for j, pat in enumerate(getattr(m.data.roles, role)):
                    if "/" in pat:
                        col, pn = pat.split("/", 1)
                        hit = any(fnmatchcase(c, col) and fnmatchcase(n, pn) for n, c in cat.items())
                    else:
                        hit = any(fnmatchcase(n, pat) for n in cat)
                    if not hit:
                        raise SpecError(spec.file, spec.where(f"data.roles.{role}[{j}]"),
                                        f"'{pat}' matches no clip or reference of the dataset")
        elif isinstance(m, _ControlStage) and m.env.references and "data" in spec.inputs:
            ref = spec.inputs["data"]
            if ref.kind != "stage" or ref.stage not in cats:
                continue
            cat = cats[ref.stage]
            for j, r in enumerate(m.env.references):
                if cat is not None and r not in cat:
                    raise SpecError(spec.file, spec.where(f"env.references[{j}]"),
                                    f"'{r}' is not a trajectory of the dataset of stage '{ref.stage}'")


@dataclass
class _StageInputs:
    """What a stage's runs consume, resolved against the upstream stages already planned."""

    ids: dict[str, Any] = field(default_factory=dict)  # name -> part of the run identity (None: not known yet)
    basis: dict[str, Any] = field(default_factory=dict)  # name -> the same, upstream runs named by their bases
    ctx: dict[str, Any] = field(default_factory=dict)  # name -> {"runs": [keys]} | {"path": str}
    deps: list[str] = field(default_factory=list)  # upstream run keys
    state: str = "done"  # done | waiting | blocked
    lock: dict | None = None  # the upstream validation stage's lock

    @property
    def unknown(self) -> bool:
        return any(v is None for v in self.ids.values())


def _stage_inputs(spec: StageSpec, stages: dict[str, StagePlan], art_hash: dict[Path, str]) -> _StageInputs:
    inp = _StageInputs()
    for in_name, ref in spec.inputs.items():
        if ref.kind == "artifact":
            if ref.path not in art_hash:
                art_hash[ref.path] = sha256_file(ref.path)
            inp.ids[in_name] = inp.basis[in_name] = "sha256:" + art_hash[ref.path]
            inp.ctx[in_name] = {"path": str(ref.path)}
            continue
        up = stages[ref.stage]
        if up.kind == "validation":  # a lock
            inp.ctx[in_name] = {"path": str(up.lock_path)}
            if up.lock is None:
                inp.state = "blocked" if up.status == "failed" else "waiting"
                inp.ids[in_name] = None
            else:
                inp.lock = up.lock
                inp.ids[in_name] = inp.basis[in_name] = "lock:" + lock_hash(up.lock)
            continue
        keys = [r.key for r in up.runs]
        inp.ctx[in_name] = {"runs": keys}
        if any(k is None for k in keys):
            inp.state = "waiting" if inp.state == "done" else inp.state
            inp.ids[in_name] = None
            continue
        inp.ids[in_name] = sorted(keys)
        inp.basis[in_name] = sorted(r.basis for r in up.runs)
        inp.deps += keys
        if any(r.status in ("failed", "blocked") for r in up.runs):
            inp.state = "blocked"
        elif inp.state == "done" and any(r.status != "done" for r in up.runs):
            inp.state = "waiting"
    return inp


@dataclass
class _Planning:
    """One stage being planned: what every planner shares (its spec, inputs, base config, the store)."""

    name: str
    spec: StageSpec
    inputs: _StageInputs
    store: RunStore
    memo: _Memo
    cv: str
    res: dict = field(init=False)  # the stage's resources (one dict for all its runs)

    def __post_init__(self):
        self.res = self.m.resources.model_dump()

    @property
    def m(self):
        return self.spec.model

    def base_cfg(self) -> dict:
        """The run config before the SDO overlay (a fresh copy)."""
        return {f: getattr(self.m, f).model_dump(mode="json") for f in self.m.run_fields()}

    def cfg(self, condition: str, cell: dict | None = None, lock: dict | None = None) -> dict:
        cfg = json.loads(json.dumps(self.base_cfg()))
        cfg["sdo"] = resolve_sdo(cfg["sdo"], condition, cell=cell, lock=lock)
        return cfg

    def run(self, condition: str, params: dict, seed: int, cfg: dict, rnd: int | None = None) -> PlannedRun:
        """A planned run: its identity, key and status (key None while an input is not known)."""
        m, inp = self.m, self.inputs
        if inp.unknown:
            return PlannedRun(None, self.name, m.kind, condition, seed, params,
                              "blocked" if inp.state == "blocked" else "waiting", self.res, rnd, cfg, {},
                              list(inp.deps), inp.ctx, "needs the lock of its validation stage")
        ident = {"kind": m.kind, "config": cfg, "condition": condition, "params": params, "seed": seed,
                 "code_version": self.cv, "inputs": inp.ids}
        key = run_key(ident)
        status, note = _status(self.memo, key, inp.state)
        return PlannedRun(key, self.name, m.kind, condition, seed, params, status, self.res,
                          rnd, cfg, ident, list(inp.deps), inp.ctx, note, _basis(ident, inp.basis))


def _plan_single(p: _Planning) -> StagePlan:
    """dataset, pretrain, calibration: one run (the stage's seed), no condition."""
    sp = StagePlan(p.name, p.m.kind, p.spec, [], "todo")
    sp.runs.append(p.run("", {}, p.m.seed, p.base_cfg()))
    return sp


def _plan_conditions(p: _Planning) -> StagePlan:
    """diagnostic, formal: every condition x seed, the SDO values from the validation lock."""
    m, lock = p.m, p.inputs.lock
    sp = StagePlan(p.name, m.kind, p.spec, [], "todo")
    for cond in m.conditions:
        for seed in m.seeds:
            sp.runs.append(p.run(cond, {}, seed, p.cfg(cond, lock=lock["locked"] if lock is not None else {})))
    return sp


def _grid(axes: dict[str, list[float]]) -> list[dict]:
    return [dict(zip(SWEPT, combo)) for combo in itertools.product(*(axes[k] for k in SWEPT))]


def _plan_validation(p: _Planning) -> StagePlan:
    """validation: the grid x seeds, then each refine round around the previous round's best cell
    (placeholders until that round is finished); frozen (shown, never run) once its lock file exists."""
    m, name, memo, res = p.m, p.name, p.memo, p.res
    sp = StagePlan(name, m.kind, p.spec, [], "todo")
    sp.lock_path = p.spec.lock_path(p.store.root)
    sp.lock = read_lock(sp.lock_path)
    axes = {k: [_r(v) for v in getattr(m.grid, k)] for k in SWEPT}
    if not p.inputs.unknown:
        round0 = [p.run("sdo", cell, seed, p.cfg("sdo", cell=cell), 0) for cell in _grid(axes) for seed in m.seeds]
        sp.basis = sha256_json(sorted(r.basis for r in round0))
    if sp.lock is not None:
        sp.status = "frozen"
        if sp.lock.get("basis") and sp.basis and sp.lock["basis"] != sp.basis:
            sp.lock_stale = (f"{display_path(sp.lock_path)}: the lock of stage '{name}' was chosen from other runs than "
                             f"this spec sweeps (grid, seeds, settings or an upstream stage changed); "
                             f"delete it to sweep again, or pass --reuse-lock to keep its values")
        for c in sp.lock.get("candidates", []):  # shown, never run again
            for rr in c.get("runs", []):
                try:
                    st = memo.state(rr["key"])
                except StoreError as e:
                    raise ValueError(f"lock file {sp.lock_path}: {e.message}") from None
                sp.runs.append(PlannedRun(rr["key"], name, m.kind, "sdo", rr["seed"],
                                          {k: c[k] for k in SWEPT}, st if st in FINISHED else "frozen",
                                          res, c.get("round"), note="frozen by lock file"))
        return sp
    all_runs: list[PlannedRun] = []
    seen: set[str] = set()
    for rnd in range(m.refine.rounds + 1):
        round_runs = []
        for cell in _grid(axes):
            cfg = p.cfg("sdo", cell=cell)
            for seed in m.seeds:
                r = p.run("sdo", cell, seed, cfg, rnd)
                if r.key is not None and r.key in seen:
                    continue  # the same cell in an earlier round: one run
                if r.key is not None:
                    seen.add(r.key)
                round_runs.append(r)
        all_runs += round_runs
        if rnd == m.refine.rounds:
            break
        if p.inputs.unknown or any(r.status not in FINISHED for r in round_runs):
            # later rounds: placeholders until this round is finished
            n_cells = math.prod(m.refine.points if len(set(axes[k])) > 1 else 1 for k in SWEPT)
            for later in range(rnd + 1, m.refine.rounds + 1):
                for _ in range(n_cells):
                    for seed in m.seeds:
                        all_runs.append(PlannedRun(None, name, m.kind, "sdo", seed, {}, "waiting", res, later,
                                                   note=f"refine round {later}: after round {later - 1}"))
            break
        best = select_best(_cell_table(p.store, all_runs))
        if best is None:
            break  # every cell failed: the stage fails below
        axes = {k: refine_axis(axes[k], best[k], m.refine.points, m.refine.shrink) for k in SWEPT}
    sp.runs = all_runs
    if all_runs and all(r.status in FINISHED for r in all_runs) and all(r.key for r in all_runs):
        sp.candidates = _cell_table(p.store, all_runs)
        sp.ready_to_lock = select_best(sp.candidates) is not None
    return sp


# how a stage of each kind expands into runs (a new stage kind adds its planner here)
PLANNERS = {
    "dataset": _plan_single, "pretrain": _plan_single, "calibration": _plan_single,
    "validation": _plan_validation, "diagnostic": _plan_conditions, "formal": _plan_conditions,
}


def _stage_status(sp: StagePlan) -> str:
    """A stage's status from its runs' (a frozen validation stage keeps 'frozen')."""
    sts = {r.status for r in sp.runs}
    if sts <= {"done"} and sp.kind != "validation":
        return "done"
    if "failed" in sts or "blocked" in sts or (sp.kind == "validation" and sts <= set(FINISHED) and not sp.ready_to_lock):
        return "failed" if sts <= {"done", "failed", "blocked"} else "partial"
    if sts & {"partial", "done"}:
        return "partial"
    if sts <= {"waiting", "blocked"}:
        return "waiting"
    return "todo"


def make_plan(study: Study, store: RunStore | str | Path, *, code_version_override: str | None = None,
              only: str | None = None) -> Plan:
    store = store if isinstance(store, RunStore) else RunStore(store)
    cv = code_version_override or code_version()
    if only and only not in study.stages:
        raise SpecError(study.file, "--only", f"unknown stage '{only}'")
    names = study.upstream(only) if only else list(study.stages)
    check_names(study, names)
    stages: dict[str, StagePlan] = {}
    art_hash: dict[Path, str] = {}
    memo = _Memo(store)
    for name in names:
        spec = study.stages[name]
        sp = PLANNERS.get(spec.model.kind, _plan_single)(_Planning(name, spec, _stage_inputs(spec, stages, art_hash), store, memo, cv))
        if sp.status != "frozen":
            sp.status = _stage_status(sp)
        stages[name] = sp
    return Plan(study, store, cv, stages)


def write_lock(sp: StagePlan, study: Study) -> dict:
    """Write a finished validation stage's lock file (atomically): the selected values + the table."""
    assert sp.candidates is not None
    best = select_best(sp.candidates)
    if best is None:
        raise ValueError(f"validation stage '{sp.name}': no cell finished without failures")
    lock = {
        "study": study.name, "stage": sp.name, "selection": sp.spec.model.selection,
        "locked": {k: best[k] for k in SWEPT},
        "best": {"mean_eval_return": best["mean_eval_return"], "std_eval_return": best["std_eval_return"],
                 "n": best["n"], "round": best["round"]},
        "candidates": sp.candidates, "created": now(),
        "basis": sp.basis,  # what the lock was chosen from (checked against later plans)
    }
    atomic_write_json(sp.lock_path, lock)
    sp.lock = lock
    return lock
