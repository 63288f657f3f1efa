"""Stage functions, registered by kind.

```python
@register_stage("pretrain")
def run_pretrain(ctx: RunContext) -> dict: ...

@register_stage("formal", grouped=True)             # runs differing only by seed / swept value /
def run_formal(ctxs: list[RunContext]) -> list: ...  # condition arrive together (one vmapped program)
```
A grouped function returns one results dict per context, in order (an element may be a
``RunFailed`` instance: that run failed, the others did not).

The default registry is filled lazily (only when something runs, never at import of
``sdo.orchestrate``) by importing ``sdo.stages`` when it exists, then every module named in the
environment variable ``SDO_STAGE_MODULES`` (comma-separated; a dotted module name or a path to a
``.py`` file), then those passed with ``sdo-run --stages-module``. A later registration of the same
kind replaces the earlier one, so test modules can stand in for the real stages.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from sdo.study import KINDS

ENV_VAR = "SDO_STAGE_MODULES"
DEFAULT_MODULES = ("sdo.stages",)


@dataclass(frozen=True)
class StageFn:
    kind: str
    fn: Callable
    grouped: bool


_REGISTRY: dict[str, StageFn] = {}
_LOADED: set[str] = set()


class RegistryError(Exception):
    pass


def register_stage(kind: str, *, grouped: bool = False):
    if kind not in KINDS:
        raise RegistryError(f"register_stage: unknown kind {kind!r} (one of {', '.join(KINDS)})")

    def deco(fn: Callable) -> Callable:
        _REGISTRY[kind] = StageFn(kind, fn, grouped)
        return fn

    return deco


def stage_modules(extra: list[str] | tuple[str, ...] = ()) -> list[str]:
    """The modules that fill the registry, in import order (paths made absolute)."""
    mods = list(DEFAULT_MODULES)
    env = os.environ.get(ENV_VAR, "")
    mods += [m.strip() for m in env.split(",") if m.strip()]
    mods += list(extra)
    out = []
    for m in mods:
        if m.endswith(".py") or os.sep in m:
            m = str(Path(m).resolve())
        if m not in out:
            out.append(m)
    return out


def _import(mod: str) -> None:
    if mod.endswith(".py") or os.sep in mod:
        p = Path(mod)
        if not p.is_file():
            raise RegistryError(f"stage module file not found: {mod}")
        name = "sdo_stage_module_" + p.stem
        spec = importlib.util.spec_from_file_location(name, p)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return
    try:
        importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if mod in DEFAULT_MODULES and e.name == mod:
            return  # the science stages are not written yet: fine as long as nothing needs them
        raise


def load_modules(modules: list[str] | tuple[str, ...]) -> None:
    for m in modules:
        if m in _LOADED:
            continue
        _import(m)
        _LOADED.add(m)


def get_stage(kind: str, modules: list[str] | tuple[str, ...] | None = None) -> StageFn:
    load_modules(stage_modules() if modules is None else modules)
    try:
        return _REGISTRY[kind]
    except KeyError:
        raise RegistryError(
            f"no stage function registered for kind '{kind}' "
            f"(modules searched: {', '.join(stage_modules() if modules is None else modules)}; "
            f"set {ENV_VAR} or pass --stages-module)"
        ) from None


def registered() -> dict[str, StageFn]:
    return dict(_REGISTRY)
