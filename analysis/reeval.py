"""Readings of ``scripts/reevaluate.py``'s files (``reports/*/reeval/*.json``) beyond the paired test
each file already holds: the same policies evaluated twice, and two stages' paired effects side by side.

    python -m analysis.reeval --repeat A.json B.json [--contrast A.json C.json] [--power A.json PCT] --out SUMMARY.json

``--repeat A B``: A and B evaluated the same runs (matched by run key; the files must name the same
stage, code version, env count and steps). For each endpoint (the re-evaluation's own, and the
stored-evaluator check ``check_eval_*`` where both files ran ``--check``) it gives each run's B - A,
their sd and largest magnitude, and how many runs repeated bit for bit: on a deterministic machine
every difference is 0.

``--contrast A C``: the paired effects (sdo - baseline per seed) of two stages' re-evaluations at the
same env count, compared as :func:`analysis.replication.contrast_stages` compares stored evaluations
(Welch t and an exact permutation test on the means, Brown-Forsythe on the spreads).

``--power A PCT``: the seeds a paired t test would need to detect an effect of PCT % of A's mean
baseline eval return, at the spread of A's own paired differences (read from an A/A stage, the noise
the paper's effect has to beat on this setup), at 80 % and 90 % power, and the power A's n has.

Reads only JSON; no JAX. Bad input: one line naming the file and what is wrong, exit status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis.replication import contrast_stages
from analysis.stats import n_required, paired_t_power
from analysis.tables import atomic_write_text

ENDPOINTS = ("eval_return", "eval_episode_length")
_NEED = ("key", "condition", "seed", "eval_return", "eval_episode_length")


class ReevalError(ValueError):
    """A re-evaluation file that cannot be read as one; the message names the file and the field."""


def load_reeval(path: str | Path) -> tuple[dict[str, Any], pd.DataFrame]:
    """The file's header (everything but ``runs``) and its runs as a table with the columns
    ``stage, key, condition, seed, status`` (``done``) and every numeric field of a run. Raises
    :class:`ReevalError` for a file that is not JSON, lacks ``stage`` or ``runs``, or whose runs miss
    a field of ``_NEED``, repeat a key, or hold a non-finite endpoint."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except OSError as e:
        raise ReevalError(f"{p}: cannot be read ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise ReevalError(f"{p}: not JSON (line {e.lineno}: {e.msg})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("stage"), str) or not isinstance(doc.get("runs"), list):
        raise ReevalError(f"{p}: not a re-evaluation file (needs a 'stage' string and a 'runs' list)")
    rows = []
    for i, r in enumerate(doc["runs"]):
        if not isinstance(r, dict):
            raise ReevalError(f"{p}: runs[{i}]: not an object")
        for f in _NEED:
            if f not in r:
                raise ReevalError(f"{p}: runs[{i}]: no '{f}'")
        for f in ENDPOINTS:
            v = r[f]
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ReevalError(f"{p}: runs[{i}].{f}: {v!r} is not a finite number")
        rows.append({"stage": doc["stage"], "status": "done", **r})
    df = pd.DataFrame(rows)
    if df.empty:
        raise ReevalError(f"{p}: 'runs' is empty")
    if df["key"].duplicated().any():
        raise ReevalError(f"{p}: run key {df.loc[df['key'].duplicated(), 'key'].iloc[0]} appears twice")
    return {k: v for k, v in doc.items() if k != "runs"}, df


@dataclass(frozen=True)
class RepeatSpread:
    """The same runs evaluated twice: B - A per run on one endpoint."""
    endpoint: str
    n: int
    n_identical: int
    sd: float
    max_abs: float
    diffs: dict[str, float]      # run key -> B - A

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def repeat_spread(a: pd.DataFrame, b: pd.DataFrame, endpoint: str) -> RepeatSpread:
    """B - A for every run key both tables hold, on ``endpoint``. Raises ValueError when a table lacks
    the column, a value is missing, or the tables share fewer than two runs."""
    for name, t in (("A", a), ("B", b)):
        if endpoint not in t:
            raise ValueError(f"{name}: no column {endpoint}")
    m = a[["key", endpoint]].merge(b[["key", endpoint]], on="key", suffixes=("_a", "_b"))
    if len(m) < 2:
        raise ValueError(f"the two evaluations share {len(m)} run(s); a repeat needs 2")
    if m[[f"{endpoint}_a", f"{endpoint}_b"]].isna().any().any():
        raise ValueError(f"{endpoint}: a shared run has no value in one evaluation")
    d = (m[f"{endpoint}_b"] - m[f"{endpoint}_a"]).to_numpy(float)
    return RepeatSpread(endpoint=endpoint, n=int(len(d)), n_identical=int((d == 0).sum()),
                        sd=float(d.std(ddof=1)), max_abs=float(np.abs(d).max()),
                        diffs={k: float(v) for k, v in zip(m["key"], d)})


@dataclass(frozen=True)
class PowerAt:
    """Seeds needed for an effect of ``effect_pct`` % of the mean baseline, at one file's paired spread."""
    effect_pct: float
    mean_baseline: float
    sd_diff: float
    n: int
    dz: float
    power_at_n: float
    n_for_80: int | None
    n_for_90: int | None
    sd_ci_low: float             # 95 % chi-square interval of sd_diff (normal differences): n pairs
    sd_ci_high: float            # pin the spread down only loosely
    n_for_80_at_sd_ci: tuple[int | None, int | None]  # n_for_80 at sd_ci_low and at sd_ci_high

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def power_at(runs: pd.DataFrame, effect_pct: float, *, endpoint: str = "eval_return",
             baseline: str = "baseline", treatment: str = "sdo") -> PowerAt:
    """d_z of an effect of ``effect_pct`` % of the mean baseline ``endpoint`` when paired differences
    spread as this table's (sd over seeds of treatment - baseline), and the pairs a two-sided paired t
    test at alpha 0.05 needs for 80 % and 90 % power. Raises ValueError for a non-finite or
    non-positive percentage, fewer than three pairs, or differences with no spread."""
    if not math.isfinite(effect_pct) or effect_pct <= 0:
        raise ValueError(f"effect {effect_pct!r} %: give a positive percentage")
    wide = runs.pivot(index="seed", columns="condition", values=endpoint)
    if baseline not in wide or treatment not in wide:
        raise ValueError(f"no {baseline} / {treatment} pairs")
    wide = wide[[baseline, treatment]].dropna()
    if len(wide) < 3:
        raise ValueError(f"{len(wide)} pair(s); a spread needs 3")
    d = (wide[treatment] - wide[baseline]).to_numpy(float)
    sd = float(d.std(ddof=1))
    if not sd > 0:
        raise ValueError("the paired differences have no spread")
    from scipy import stats as sps

    mb = float(wide[baseline].mean())
    eff = effect_pct / 100.0 * mb
    dz = eff / sd
    k = len(d) - 1
    lo = sd * math.sqrt(k / sps.chi2.ppf(0.975, k))
    hi = sd * math.sqrt(k / sps.chi2.ppf(0.025, k))
    return PowerAt(effect_pct=float(effect_pct), mean_baseline=mb, sd_diff=sd, n=int(len(d)), dz=dz,
                   power_at_n=paired_t_power(dz, len(d)), n_for_80=n_required(dz, power=0.8),
                   n_for_90=n_required(dz, power=0.9), sd_ci_low=float(lo), sd_ci_high=float(hi),
                   n_for_80_at_sd_ci=(n_required(eff / lo, power=0.8), n_required(eff / hi, power=0.8)))


def _same(h_a: dict, h_b: dict, fields: tuple[str, ...], pa: str, pb: str) -> None:
    for f in fields:
        if h_a.get(f) != h_b.get(f):
            raise ReevalError(f"{pb}: {f} {h_b.get(f)!r} differs from {pa}'s {h_a.get(f)!r}")


def summarize(repeat: tuple[str, str] | None = None, contrast: tuple[str, str] | None = None,
              power: tuple[str, float] | None = None) -> dict[str, Any]:
    """What ``main`` writes: ``repeat``, ``contrast`` and/or ``power`` readings with their files."""
    out: dict[str, Any] = {}
    if repeat:
        (ha, a), (hb, b) = load_reeval(repeat[0]), load_reeval(repeat[1])
        _same(ha, hb, ("stage", "code_version", "envs", "steps", "seed_offset"), repeat[0], repeat[1])
        eps = [e for e in ENDPOINTS]
        eps += [f"check_{e}" for e in ENDPOINTS if f"check_{e}" in a and f"check_{e}" in b]
        out["repeat"] = {"files": list(repeat), "stage": ha["stage"], "envs": ha.get("envs"),
                         "devices": [ha.get("device"), hb.get("device")],
                         "measured_at": [ha.get("measured_at"), hb.get("measured_at")],
                         "endpoints": {e: repeat_spread(a, b, e).to_dict() for e in eps}}
    if contrast:
        (ha, a), (hc, c) = load_reeval(contrast[0]), load_reeval(contrast[1])
        _same(ha, hc, ("envs", "steps", "seed_offset"), contrast[0], contrast[1])
        if ha["stage"] == hc["stage"]:
            raise ReevalError(f"{contrast[1]}: names the same stage as {contrast[0]} ({ha['stage']}); "
                              "a contrast needs two stages")
        runs = pd.concat([a, c], ignore_index=True)
        out["contrast"] = {"files": list(contrast), "envs": ha.get("envs"),
                           "endpoints": {e: contrast_stages(runs, ha["stage"], hc["stage"], endpoint=e).to_dict()
                                         for e in ENDPOINTS}}
    if power:
        h, runs = load_reeval(power[0])
        try:
            pw = power_at(runs, float(power[1]))
        except ValueError as e:
            raise ReevalError(f"{power[0]}: --power: {e}") from None
        out["power"] = {"file": power[0], "stage": h["stage"], "envs": h.get("envs"), **pw.to_dict()}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m analysis.reeval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", nargs=2, metavar=("A", "B"), help="two evaluations of the same runs")
    ap.add_argument("--contrast", nargs=2, metavar=("A", "C"), help="two stages' re-evaluations")
    ap.add_argument("--power", nargs=2, metavar=("A", "PCT"),
                    help="seeds needed for a PCT %% effect at A's paired spread")
    ap.add_argument("--out", help="write the summary here (JSON) as well as printing it")
    args = ap.parse_args(argv)
    if not args.repeat and not args.contrast and not args.power:
        print("error: give --repeat A B, --contrast A C and/or --power A PCT", file=sys.stderr)
        return 2
    pw = None
    if args.power:
        try:
            pw = (args.power[0], float(args.power[1]))
        except ValueError:
            print(f"error: --power {args.power[0]} {args.power[1]}: PCT is not a number", file=sys.stderr)
            return 2
    try:
        s = summarize(tuple(args.repeat) if args.repeat else None, tuple(args.contrast) if args.contrast else None, pw)
    except ReevalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # too few shared runs or paired seeds
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(s, indent=2, sort_keys=True) + "\n"
    if args.out:
        atomic_write_text(args.out, text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
