"""Study specs: YAML files (data only) validated into typed stage models.

A spec file holds either ONE stage (top-level ``kind:``) or a ``stages:`` list, plus ``study:``
(the MLflow experiment name; required in the file named on the command line, ignored in files
pulled in as inputs). A stage names its inputs as references:

* ``stage-name``                    a stage of the same study;
* ``path/to/file.yaml[#stage]``     a stage of another spec file (relative to the referring file);
  that file's stages are loaded into the study, recursively; file cycles are refused;
* ``artifact:path``                 a stored file (relative to the referring file) whose sha256
  enters the identity of every run that reads it.

Every problem is raised as :class:`SpecError`, whose ``str()`` is ONE line
``<file>: <field.path>: <message>``; the CLI prints it and exits 2 before anything is written.

YAML is read as data only: tags are refused, a key repeated in one mapping is refused (with both
lines), and aliases are bounded (the document, aliases expanded, may hold at most ``MAX_NODES``
nodes, counted without expanding them), so an alias bomb is refused in milliseconds. Values are range
checked by the models (``sdo.config``), names (``study``, stage names) are plain names that can never
be paths, seeds and conditions are unique, and a ``store:`` lock file stays inside the store.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
import re
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sdo.config import (
    CalibrationConfig,
    DatasetConfig,
    EnvConfig,
    EvalConfig,
    PPOConfig,
    PredictorConfig,
    PredictorTrainConfig,
    SDOConfig,
)
from sdo.study import CONDITIONS, FORMAL_CONDITIONS, KINDS

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"  # study and stage names: never a path, <= 64 chars
MAX_NODES = 100_000  # YAML nodes of a spec, aliases expanded (the largest shipped spec has < 1,000)
Seed = Annotated[int, Field(ge=0, lt=2**31)]


class SpecError(Exception):
    """A refused spec: ``<file>: <field.path>: <message>`` on one line."""

    def __init__(self, file: str | os.PathLike | None, where: str, message: str):
        self.file = display_path(file) if file is not None else "<spec>"
        self.where = where
        self.message = " ".join(str(message).split())  # one line, always
        super().__init__(f"{self.file}: {where}: {self.message}" if where else f"{self.file}: {self.message}")


def display_path(p: str | os.PathLike) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    p = Path(p)
    try:
        rel = os.path.relpath(p.resolve(), Path.cwd().resolve())
    except ValueError:
        return str(p)
    return str(p) if rel.startswith("..") else rel


# --------------------------------------------------------------------------------------- models
class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


def _unique(values: list, what: str) -> list:
    seen = set()
    for v in values:
        if v in seen:
            raise ValueError(f"{what} {v!r} is listed twice (each would run the same runs again)")
        seen.add(v)
    return values


class Resources(_M):
    num_gpus: float = Field(0.0, ge=0)
    num_cpus: float = Field(1.0, ge=0)
    group_size: int = Field(1, ge=1)  # runs of this stage that may share one task (vmapped together)


class Grid(_M):
    beta: list[Annotated[float, Field(ge=0)]] = Field(min_length=1)
    lambda_ref: list[Annotated[float, Field(ge=0)]] = Field(min_length=1)
    tau_energy: list[Annotated[float, Field(gt=0)]] = Field(min_length=1)
    tau_distance: list[Annotated[float, Field(gt=0)]] = Field(min_length=1)

    @field_validator("beta", "lambda_ref", "tau_energy", "tau_distance")
    @classmethod
    def _distinct(cls, v: list[float]) -> list[float]:
        return _unique(v, "value")


class Refine(_M):
    rounds: int = Field(0, ge=0)
    points: int = Field(3, ge=2)
    shrink: float = Field(0.5, gt=0, le=1)


class StageBase(_M):
    kind: str
    name: str = Field(min_length=1, pattern=NAME_PATTERN)
    inputs: dict[str, str] = Field(default_factory=dict)
    resources: Resources = Field(default_factory=Resources)

    @model_validator(mode="after")
    def _inputs(self):
        need = type(self).required_inputs()
        missing = [n for n in need if n not in self.inputs]
        if missing:
            raise ValueError(f"missing input '{missing[0]}' (a {self.kind} stage needs: {', '.join(need)})")
        return self

    @classmethod
    def required_inputs(cls) -> tuple[str, ...]:
        return ()

    def run_fields(self) -> tuple[str, ...]:
        """The config fields that decide a run's result (and enter its identity)."""
        raise NotImplementedError


class DatasetStage(StageBase):
    kind: Literal["dataset"]
    data: DatasetConfig
    seed: Seed = 0

    def run_fields(self):
        return ("data",)


class PretrainStage(StageBase):
    kind: Literal["pretrain"]
    model: PredictorConfig = Field(default_factory=PredictorConfig)
    train: PredictorTrainConfig = Field(default_factory=PredictorTrainConfig)
    seed: Seed = 0

    @classmethod
    def required_inputs(cls):
        return ("data",)

    def run_fields(self):
        return ("model", "train")


class CalibrationStage(StageBase):
    kind: Literal["calibration"]
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    seed: Seed = 0

    @classmethod
    def required_inputs(cls):
        return ("data", "predictor")

    def run_fields(self):
        return ("calibration",)


class _ControlStage(StageBase):
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    env: EnvConfig = Field(default_factory=EnvConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    sdo: SDOConfig = Field(default_factory=SDOConfig)

    def run_fields(self):
        return ("ppo", "env", "eval", "sdo")


class ValidationStage(_ControlStage):
    kind: Literal["validation"]
    grid: Grid
    refine: Refine = Field(default_factory=Refine)
    seeds: list[Seed] = Field(default_factory=lambda: [0, 1, 2], min_length=1)
    selection: Literal["max_mean_eval_return"] = "max_mean_eval_return"
    lock_file: str = Field(min_length=1)

    _seeds = field_validator("seeds")(lambda v: _unique(v, "seed"))

    @field_validator("lock_file")
    @classmethod
    def _lock_inside(cls, v: str) -> str:
        if v.startswith("store:"):
            rel = v[len("store:"):]
            parts = Path(rel).parts
            if not rel.strip("/") or Path(rel).is_absolute() or ".." in parts:
                raise ValueError(f"'{v}': a store: lock file is a path inside the store (no '..', not absolute)")
        return v

    @classmethod
    def required_inputs(cls):
        return ("data", "calibration")


class DiagnosticStage(_ControlStage):
    kind: Literal["diagnostic"]
    conditions: list[Literal[CONDITIONS]] = Field(default_factory=lambda: list(CONDITIONS), min_length=1)
    seeds: list[Seed] = Field(default_factory=lambda: [0, 1, 2], min_length=1)

    _seeds = field_validator("seeds")(lambda v: _unique(v, "seed"))
    _conds = field_validator("conditions")(lambda v: _unique(v, "condition"))

    @classmethod
    def required_inputs(cls):
        return ("data", "calibration", "lock")


class FormalStage(_ControlStage):
    kind: Literal["formal"]
    conditions: list[Literal[FORMAL_CONDITIONS]] = Field(default_factory=lambda: list(FORMAL_CONDITIONS), min_length=1)
    seeds: list[Seed] = Field(default_factory=lambda: [0, 1, 2, 3, 4], min_length=1)

    _seeds = field_validator("seeds")(lambda v: _unique(v, "seed"))
    _conds = field_validator("conditions")(lambda v: _unique(v, "condition"))

    @classmethod
    def required_inputs(cls):
        return ("data", "calibration", "lock")


STAGE_MODELS: dict[str, type[StageBase]] = {
    "dataset": DatasetStage,
    "pretrain": PretrainStage,
    "calibration": CalibrationStage,
    "validation": ValidationStage,
    "diagnostic": DiagnosticStage,
    "formal": FormalStage,
}


# Typed views of one run's resolved config (RunContext.cfg).
class DatasetRunConfig(_M):
    data: DatasetConfig


class PretrainRunConfig(_M):
    model: PredictorConfig
    train: PredictorTrainConfig


class CalibrationRunConfig(_M):
    calibration: CalibrationConfig


class ControlRunConfig(_M):
    ppo: PPOConfig
    env: EnvConfig
    eval: EvalConfig
    sdo: SDOConfig


RUN_CONFIG_MODELS: dict[str, type[_M]] = {
    "dataset": DatasetRunConfig,
    "pretrain": PretrainRunConfig,
    "calibration": CalibrationRunConfig,
    "validation": ControlRunConfig,
    "diagnostic": ControlRunConfig,
    "formal": ControlRunConfig,
}


def typed_run_config(kind: str, config: dict) -> _M:
    return RUN_CONFIG_MODELS[kind].model_validate_json(json.dumps(config))


# ------------------------------------------------------------------------------------ the study
@dataclass(frozen=True)
class InputRef:
    """A resolved input reference."""

    kind: Literal["stage", "artifact"]
    stage: str | None = None  # for kind == "stage"
    path: Path | None = None  # for kind == "artifact" (absolute)
    text: str = ""  # as written in the spec


@dataclass
class StageSpec:
    model: StageBase
    file: Path  # absolute path of the spec file that defines it
    index: int | None  # position in that file's ``stages:`` list (None for a single-stage file)
    inputs: dict[str, InputRef] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def kind(self) -> str:
        return self.model.kind

    def where(self, sub: str = "") -> str:
        base = f"stages[{self.index}]" if self.index is not None else ""
        return ".".join(p for p in (base, sub) if p) if not sub.startswith("[") else base + sub

    def lock_path(self, store_root: Path | None = None) -> Path | None:
        """The lock file: relative to the spec file, or to the run store with a ``store:`` prefix
        (a lock that belongs to one store, as the quickstart's does)."""
        if isinstance(self.model, ValidationStage):
            text = self.model.lock_file
            if text.startswith("store:"):
                root = (Path(store_root) if store_root is not None else Path("runs")).resolve()
                p = (root / text[len("store:"):].lstrip("/")).resolve()
                if p != root and root not in p.parents:  # a symlink out of the store
                    raise SpecError(self.file, self.where("lock_file"), f"'{text}' resolves outside the store {root}")
                return p
            p = Path(text)
            return p if p.is_absolute() else (self.file.parent / p).resolve()
        return None


@dataclass
class Study:
    name: str
    file: Path  # the top-level spec file (absolute)
    stages: dict[str, StageSpec]  # topological order (every stage after its inputs)
    overrides: tuple[str, ...] = ()

    def spec_hash(self) -> str:
        return sha256_json(self.resolved())[:16]

    def resolved(self) -> dict:
        """The whole study with defaults filled in (what the MLflow 'resolved spec' artifact holds)."""
        return {
            "study": self.name,
            "stages": [
                {**s.model.model_dump(mode="json"), "_file": display_path(s.file)} for s in self.stages.values()
            ],
        }

    def upstream(self, name: str) -> list[str]:
        """Every stage that ``name`` depends on (transitively), plus itself, in topological order."""
        need: set[str] = set()

        def visit(n: str):
            if n in need:
                return
            need.add(n)
            for ref in self.stages[n].inputs.values():
                if ref.kind == "stage":
                    visit(ref.stage)

        visit(name)
        return [n for n in self.stages if n in need]


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def sha256_json(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


# --------------------------------------------------------------------------------------- loading
def _fmt_loc(loc: tuple, prefix: str = "") -> str:
    out = prefix
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


class _YAMLRefused(Exception):
    def __init__(self, where: str, message: str):
        self.where, self.message = where, message
        super().__init__(message)


def _at(mark) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""


class _SpecLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys and bounds what aliases expand to."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # SafeLoader refuses it below with its own message
                if key in seen:
                    raise _YAMLRefused(_at(key_node.start_mark),
                                       f"duplicate key {key!r} (first on line {seen[key].line + 1}); "
                                       f"a key may appear once in a mapping")
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _expanded_size(root, limit: int) -> int:
    """Nodes of the document with every alias expanded, counted on the node graph (aliases are
    shared node objects there), so a bomb is measured without being expanded."""
    memo: dict[int, int] = {}
    busy: set[int] = set()

    def size(n) -> int:
        k = id(n)
        if k in memo:
            return memo[k]
        if k in busy:
            raise _YAMLRefused(_at(n.start_mark), "recursive alias (a structure that contains itself)")
        busy.add(k)
        if isinstance(n, yaml.MappingNode):
            t = 1 + sum(size(a) + size(b) for a, b in n.value)
        elif isinstance(n, yaml.SequenceNode):
            t = 1 + sum(size(c) for c in n.value)
        else:
            t = 1
        busy.discard(k)
        memo[k] = t = min(t, limit + 1)
        return t

    return size(root)


def safe_yaml(text: str, max_nodes: int = MAX_NODES) -> Any:
    """Parse YAML as plain data: tags refused (ConstructorError), duplicate keys and alias bombs
    refused (_YAMLRefused)."""
    loader = _SpecLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        n = _expanded_size(node, max_nodes)
        if n > max_nodes:
            raise _YAMLRefused("", f"the document expands to more than {max_nodes:,} nodes through its aliases "
                                   f"(an alias bomb?); write the values out or use fewer aliases")
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _read_yaml(path: Path) -> Any:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SpecError(path, "", "file not found") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        raise SpecError(path, "", f"cannot read: {e.__class__.__name__}") from None
    try:
        return safe_yaml(text)
    except _YAMLRefused as e:
        raise SpecError(path, e.where, e.message) from None
    except RecursionError:
        raise SpecError(path, "", "YAML nested too deeply") from None
    except yaml.constructor.ConstructorError as e:
        mark = e.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        tag = ""
        if e.problem and "tag" in e.problem:
            tag = e.problem.split("tag", 1)[1].strip().strip("'")
            tag = ": " + tag.replace("tag:yaml.org,2002:", "!!")
        raise SpecError(path, where, f"object tags are not allowed, specs are data only{tag}") from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise SpecError(path, where, f"YAML syntax error: {e.problem or e.context}") from None
    except yaml.YAMLError as e:
        raise SpecError(path, "", f"YAML error: {e}") from None


def _parse_override(text: str) -> tuple[list[str | int], Any]:
    if "=" not in text:
        raise SpecError(None, f"--set {text}", "expected path.to.field=value")
    key, raw = text.split("=", 1)
    parts: list[str | int] = []
    for tok in key.replace("[", ".").replace("]", "").split("."):
        if tok == "":
            raise SpecError(None, f"--set {text}", "empty field name in path")
        parts.append(int(tok) if tok.isdigit() else tok)
    try:
        value = safe_yaml(raw) if raw != "" else ""
    except _YAMLRefused as e:
        raise SpecError(None, f"--set {text}", e.message) from None
    except (yaml.YAMLError, RecursionError):
        raise SpecError(None, f"--set {text}", "value is not valid YAML") from None
    return parts, value


def _apply(data: Any, parts: list, value: Any, text: str) -> None:
    cur = data
    for i, p in enumerate(parts[:-1]):
        if isinstance(cur, list) and isinstance(p, int):
            if p >= len(cur):
                raise SpecError(None, f"--set {text}", f"index {p} out of range")
            cur = cur[p]
        elif isinstance(cur, dict):
            if p not in cur or cur[p] is None:
                cur[p] = {}
            cur = cur[p]
        else:
            raise SpecError(None, f"--set {text}", f"'{p}' is not a mapping or list")
        if not isinstance(cur, (dict, list)):
            raise SpecError(None, f"--set {text}", f"'{'.'.join(map(str, parts[: i + 1]))}' is not a mapping")
    last = parts[-1]
    if isinstance(cur, list) and isinstance(last, int):
        if last >= len(cur):
            raise SpecError(None, f"--set {text}", f"index {last} out of range")
        cur[last] = value
    elif isinstance(cur, dict):
        cur[str(last)] = value
    else:
        raise SpecError(None, f"--set {text}", "target is not a mapping")


class _Loader:
    def __init__(self, overrides: list[str]):
        self.overrides = [(t, *_parse_override(t)) for t in overrides]
        self.used: set[str] = set()
        self.files: dict[Path, list[StageSpec]] = {}
        self.stages: dict[str, StageSpec] = {}
        self.stack: list[Path] = []

    def _stage_overrides(self, raw: dict) -> None:
        name = raw.get("name")
        for text, parts, value in self.overrides:
            if parts and parts[0] == name and len(parts) > 1:
                _apply(raw, parts[1:], value, text)
                self.used.add(text)

    def load_file(self, path: Path, top: bool) -> list[StageSpec]:
        path = path.resolve()
        if path in self.stack:
            chain = " -> ".join(display_path(p) for p in self.stack[self.stack.index(path):] + [path])
            raise SpecError(self.stack[-1], "inputs", f"cycle of spec files: {chain}")
        if path in self.files:
            return self.files[path]
        data = _read_yaml(path)
        if not isinstance(data, dict):
            raise SpecError(path, "", "a spec must be a mapping with 'study' and 'kind' or 'stages'")
        if top:
            for text, parts, value in self.overrides:
                if parts[0] in data or parts[0] in ("stages", "study") or (
                    "kind" in data and parts[0] in STAGE_MODELS.get(data.get("kind"), StageBase).model_fields
                ):
                    if parts[0] != data.get("name"):
                        _apply(data, parts, value, text)
                        self.used.add(text)
            study = data.get("study")
            if study is None:
                raise SpecError(path, "study", "Field required")
            if not isinstance(study, str) or not study.strip():
                raise SpecError(path, "study", "Input should be a non-empty string")
            if not re.match(NAME_PATTERN, study):
                raise SpecError(path, "study", f"'{study}' is not a plain name (letters, digits, '_', '.', '-'; "
                                               f"starting with a letter or digit; at most 64 characters)")
            self.study = study
        includes = data.pop("include", [])
        if not isinstance(includes, list) or not all(isinstance(x, str) for x in includes):
            raise SpecError(path, "include", "Input should be a list of spec file paths")
        self.stack.append(path)
        try:
            specs = self._stages_of(path, data)
            # `include:` pulls other spec files' stages into the study without making them inputs
            # (they run too, but do not enter this file's run identities)
            for i, inc in enumerate(includes):
                q = Path(inc) if Path(inc).is_absolute() else (path.parent / inc)
                if not q.is_file():
                    raise SpecError(path, f"include[{i}]", f"file not found: {inc}")
                self.load_file(q, top=False)
        finally:
            self.stack.pop()
        self.files[path] = specs
        return specs

    def _stages_of(self, path: Path, data: dict) -> list[StageSpec]:
        if "stages" in data:
            extra = sorted(set(data) - {"study", "stages", "include"})
            if extra:
                raise SpecError(path, extra[0], "Extra inputs are not permitted (a file with 'stages' holds only 'study' and 'stages')")
            raws = data["stages"]
            if not isinstance(raws, list) or not raws:
                raise SpecError(path, "stages", "Input should be a non-empty list of stages")
            items = [(i, r) for i, r in enumerate(raws)]
        elif "kind" in data:
            items = [(None, {k: v for k, v in data.items() if k not in ("study", "include")})]
        else:
            raise SpecError(path, "", "a spec needs 'kind' (one stage) or 'stages' (a list of stages)")
        specs = []
        for idx, raw in items:
            base = f"stages[{idx}]" if idx is not None else ""
            if not isinstance(raw, dict):
                raise SpecError(path, base or "kind", "Input should be a mapping (a stage)")
            raw = dict(raw)
            self._stage_overrides(raw)
            kind = raw.get("kind")
            if kind not in STAGE_MODELS:
                msg = "Field required" if kind is None else (
                    "Input should be " + ", ".join(f"'{k}'" for k in KINDS[:-1]) + f" or '{KINDS[-1]}'"
                )
                raise SpecError(path, _fmt_loc(("kind",), base), msg)
            try:
                model = STAGE_MODELS[kind].model_validate_json(json.dumps(raw, default=_json_default))
            except ValidationError as e:
                err = e.errors()[0]
                loc = tuple(err["loc"])
                msg = err["msg"]
                if msg.startswith("Value error, "):
                    msg = msg[len("Value error, "):]
                if not loc and msg.startswith("missing input"):
                    loc = ("inputs",)
                raise SpecError(path, _fmt_loc(loc, base), msg) from None
            except _NotData as e:
                raise SpecError(path, base or "", str(e)) from None
            spec = StageSpec(model=model, file=path, index=idx)
            if model.name in self.stages:
                other = self.stages[model.name]
                raise SpecError(path, _fmt_loc(("name",), base),
                                f"duplicate stage name '{model.name}' (also in {display_path(other.file)})")
            self.stages[model.name] = spec
            specs.append(spec)
        for spec in specs:
            for in_name, text in spec.model.inputs.items():
                spec.inputs[in_name] = self._resolve(spec, in_name, text, specs)
        return specs

    def _resolve(self, spec: StageSpec, in_name: str, text: str, siblings: list[StageSpec]) -> InputRef:
        where = spec.where(f"inputs.{in_name}")
        text_s = text.strip()
        if text_s.startswith("artifact:"):
            rel = text_s[len("artifact:"):].strip()
            p = Path(rel) if Path(rel).is_absolute() else (spec.file.parent / rel)
            if not p.is_file():
                raise SpecError(spec.file, where, f"artifact not found: {rel}")
            return InputRef("artifact", path=p.resolve(), text=text)
        file_part, _, frag = text_s.partition("#")
        if file_part.endswith((".yaml", ".yml")) or "#" in text_s:
            p = Path(file_part) if Path(file_part).is_absolute() else (spec.file.parent / file_part)
            if not p.is_file():
                raise SpecError(spec.file, where, f"file not found: {file_part}")
            sub = self.load_file(p, top=False)
            if frag:
                match = [s for s in sub if s.name == frag]
                if not match:
                    raise SpecError(spec.file, where, f"no stage '{frag}' in {file_part}")
                target = match[0]
            elif len(sub) == 1:
                target = sub[0]
            else:
                raise SpecError(spec.file, where, f"{file_part} has {len(sub)} stages: name one as {file_part}#<stage>")
            return InputRef("stage", stage=target.name, text=text)
        # a stage of the same study: first this file, then any loaded file
        if text_s in {s.name for s in siblings} or text_s in self.stages:
            return InputRef("stage", stage=text_s, text=text)
        raise SpecError(spec.file, where, f"unknown stage '{text_s}'")


class _NotData(ValueError):
    pass


def _json_default(obj):
    raise _NotData(f"value of type {type(obj).__name__} is not allowed (use numbers, strings, lists, mappings)")


def _check_kinds(study_stages: dict[str, StageSpec]) -> None:
    """Inputs must point at stages of the expected kind (data -> dataset, lock -> validation...)."""
    expect = {"data": ("dataset",), "predictor": ("pretrain",), "calibration": ("calibration",), "lock": ("validation",)}
    for s in study_stages.values():
        for in_name, ref in s.inputs.items():
            if ref.kind != "stage" or in_name not in expect:
                continue
            got = study_stages[ref.stage].kind
            if got not in expect[in_name]:
                raise SpecError(s.file, s.where(f"inputs.{in_name}"),
                                f"stage '{ref.stage}' is a {got} stage; expected {' or '.join(expect[in_name])}")


def _toposort(stages: dict[str, StageSpec]) -> dict[str, StageSpec]:
    order: list[str] = []
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(n: str):
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cyc = path[path.index(n):] + [n]
            s = stages[cyc[0]]
            in_name = next(k for k, r in s.inputs.items() if r.kind == "stage" and r.stage == cyc[1])
            raise SpecError(s.file, s.where(f"inputs.{in_name}"), "cycle of stages: " + " -> ".join(cyc))
        state[n] = 1
        path.append(n)
        for ref in stages[n].inputs.values():
            if ref.kind == "stage":
                visit(ref.stage)
        path.pop()
        state[n] = 2
        order.append(n)

    for n in stages:
        visit(n)
    return {n: stages[n] for n in order}


def load_study(path: str | os.PathLike, overrides: list[str] | tuple[str, ...] = ()) -> Study:
    """Load, override (``--set``), validate and resolve a spec file and everything it pulls in."""
    path = Path(path)
    loader = _Loader(list(overrides))
    try:
        loader.load_file(path, top=True)
        for text, parts, _ in loader.overrides:
            if text not in loader.used:
                raise SpecError(path, f"--set {text}", f"no stage or field '{parts[0]}'")
        stages = _toposort(loader.stages)
        _check_kinds(stages)
    except SpecError as e:
        if e.file == "<spec>":
            e = SpecError(path, e.where, e.message)
        raise e from None
    return Study(name=loader.study, file=path.resolve(), stages=stages, overrides=tuple(overrides))
