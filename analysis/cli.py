"""``sdo-report``: paired statistics on a CSV, or a study report.

    sdo-report paired FILE.csv [--baseline COL] [--treatment COL] [--json] [--alpha A] [--seed S] [--n-boot N]
    sdo-report SPEC [--out DIR] [--store DIR]          study report via the run store
    sdo-report --experiment NAME [--out DIR] [--store DIR]
    sdo-report --tables DIR [--out DIR] [--study NAME]  study report from CSV/JSON tables (runs.csv, ...)

Dispatch: a first argument ``paired`` selects the paired subcommand; anything else is the report path.
Bad input exits with status 2 and one line ``FILE: message`` on stderr; a spec none of whose runs is
in the store exits with status 1 and one line saying what to run.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd

from analysis.report import NothingToReport, StudyTables, build_report
from analysis.stats import paired_compare


class InputError(Exception):
    """Bad input file; message is the one line printed."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own convention)
        self.exit(2, f"{self.prog}: {message}\n")


# -------------------------------------------------------------------------------------------- paired
def load_pairs(path: str, baseline: str, treatment: str) -> tuple[np.ndarray, np.ndarray, list]:
    """Read a one-row-per-seed CSV and return (baseline, treatment, seed labels); InputError if bad."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such file")
    if p.is_dir():
        raise InputError(f"{path}: is a directory, expected a CSV file")
    try:
        df = pd.read_csv(p, dtype=str, keep_default_na=False, skipinitialspace=True)
    except pd.errors.EmptyDataError:
        raise InputError(f"{path}: empty file (no header)") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: not a readable CSV: {msg}") from None
    df.columns = [str(c).strip() for c in df.columns]
    for col in (baseline, treatment):
        if col not in df.columns:
            raise InputError(f"{path}: no column '{col}'; columns are: {', '.join(df.columns)}")
    seed_col = "seed" if "seed" in df.columns else None
    b, t, seeds = [], [], []
    for i, row in df.iterrows():
        line = i + 2  # 1-based file line (header is line 1)
        where = f"row {i + 1} (line {line}" + (f", seed {row[seed_col]}" if seed_col else "") + ")"
        vals = []
        for col in (baseline, treatment):
            raw = str(row[col]).strip()
            if raw == "" or raw.lower() in ("nan", "na", "null", "none"):
                raise InputError(f"{path}: {where}: '{col}' is empty/NaN (unequal pairs)")
            try:
                v = float(raw)
            except ValueError:
                raise InputError(f"{path}: {where}: '{col}' value {raw!r} is not a number") from None
            if not math.isfinite(v):
                raise InputError(f"{path}: {where}: '{col}' value {raw!r} is not finite")
            vals.append(v)
        b.append(vals[0])
        t.append(vals[1])
        seeds.append(row[seed_col] if seed_col else i)
    if len(b) < 2:
        raise InputError(f"{path}: {len(b)} pair(s) of '{baseline}'/'{treatment}'; need at least 2")
    if seed_col and len(set(seeds)) != len(seeds):
        dup = next(s for s in seeds if seeds.count(s) > 1)
        raise InputError(f"{path}: seed {dup} appears more than once (one row per seed expected)")
    return np.array(b), np.array(t), seeds


def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _stats_rows(res) -> list[tuple[str, str]]:
    """(label, value) lines of the readable paired summary."""
    stats_rows = [
        ("mean baseline ± sd", f"{res.mean_baseline:.4f} ± {res.sd_baseline:.4f}"),
        ("mean treatment ± sd", f"{res.mean_treatment:.4f} ± {res.sd_treatment:.4f}"),
        ("mean difference ± sd", f"{res.mean_diff:+.4f} ± {res.sd_diff:.4f}"),
        ("mean relative difference", "—" if res.mean_relative_diff_pct is None else f"{res.mean_relative_diff_pct:+.3f} %"),
        ("relative difference of means", "—" if res.relative_mean_diff_pct is None else f"{res.relative_mean_diff_pct:+.3f} %"),
        ("d_z / Hedges' g", f"{_fmt(res.dz)} / {_fmt(res.hedges_g)}"),
        ("paired t (df)", f"{_fmt(res.t_statistic)} ({res.t_df})"),
        ("paired t p", _fmt(res.t_pvalue)),
        (f"{1 - res.alpha:.0%} CI (t)", f"[{_fmt(res.ci_low)}, {_fmt(res.ci_high)}]"),
        ("Wilcoxon W, p", f"{_fmt(res.wilcoxon_statistic)}, {_fmt(res.wilcoxon_pvalue)} ({res.wilcoxon_method})"),
        ("smallest exact p at this n", _fmt(res.min_exact_pvalue)),
        ("sign-flip permutation p", f"{_fmt(res.perm_pvalue)} ({res.perm_method})"),
        (f"bootstrap CI ({res.boot_method})", f"[{_fmt(res.boot_ci_low)}, {_fmt(res.boot_ci_high)}]"),
        ("Hodges-Lehmann [CI]", f"{_fmt(res.hodges_lehmann)} [{_fmt(res.hl_ci_low)}, {_fmt(res.hl_ci_high)}] "
                                f"(coverage {res.hl_ci_coverage:.4f})"),
        ("positive / negative / zero", f"{res.n_positive} / {res.n_negative} / {res.n_zero}"),
        ("min detectable d_z (80 %)", _fmt(res.min_detectable_dz)),
        ("seeds for observed d_z (80 %)", _fmt(res.n_required)),
    ]
    return stats_rows


def _render(res, seeds, b, t, path) -> str:
    header = [f"Paired comparison: {res.label_treatment} vs {res.label_baseline} ({path}, n = {res.n})", ""]
    stats_rows = _stats_rows(res)
    lb, lt = res.label_baseline, res.label_treatment
    rows = [("seed", lb, lt, "difference", "relative %")]
    for s, x, y, dd, rel in zip(seeds, b, t, res.differences, res.relative_diff_pct):
        rows.append((str(s), f"{x:.4f}", f"{y:.4f}", f"{dd:+.4f}", "—" if rel is None else f"{rel:+.3f}%"))
    rows.append(("mean", f"{res.mean_baseline:.4f}", f"{res.mean_treatment:.4f}", f"{res.mean_diff:+.4f}",
                 "—" if res.relative_mean_diff_pct is None else f"{res.relative_mean_diff_pct:+.3f}%"))
    w = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = list(header)
    for k, r in enumerate(rows):
        lines.append("  ".join(c.rjust(w[i]) for i, c in enumerate(r)))
        if k == 0 or k == len(rows) - 2:
            lines.append("  ".join("-" * w[i] for i in range(5)))
    lines.append("")
    kw = max(len(k) for k, _ in stats_rows)
    lines += [f"{k.ljust(kw)}  {v}" for k, v in stats_rows]
    if res.warnings:
        lines.append("")
        lines += [f"note: {x}" for x in res.warnings]
    return "\n".join(lines)


def paired_main(argv: Sequence[str]) -> int:
    ap = _Parser(prog="sdo-report paired", description="Paired comparison of two columns of a per-seed CSV")
    ap.add_argument("file", help="a CSV with one row per seed (optional 'seed' column) and one column per arm")
    ap.add_argument("--baseline", default="baseline", help="column of the baseline arm (default: baseline)")
    ap.add_argument("--treatment", default="sdo", help="column of the treatment arm (default: sdo)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the readable summary")
    ap.add_argument("--alpha", type=float, default=0.05, help="two-sided level of the tests and CIs (default 0.05)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the bootstrap and permutation test (default 0)")
    ap.add_argument("--n-boot", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    a = ap.parse_args(list(argv))
    if not 0 < a.alpha < 1:
        print(f"{a.file}: --alpha must be in (0, 1), got {a.alpha}", file=sys.stderr)
        return 2
    try:
        b, t, seeds = load_pairs(a.file, a.baseline, a.treatment)
    except InputError as e:
        print(str(e), file=sys.stderr)
        return 2

    res = paired_compare(b, t, alpha=a.alpha, seed=a.seed, n_boot=a.n_boot, labels=(a.baseline, a.treatment))
    if a.json:
        d = res.to_dict()
        d["file"] = a.file
        d["seeds"] = [str(s) for s in seeds]
        print(json.dumps(d, allow_nan=False))
    else:
        print(_render(res, seeds, b, t, a.file))
    return 0


# -------------------------------------------------------------------------------------------- report
def report_main(argv: Sequence[str], from_spec: Callable[..., Any] | None = None) -> int:
    """``sdo-report SPEC | --experiment NAME | --tables DIR``. ``from_spec`` builds the report of a spec or
    an experiment from the run store (``sdo.orchestrate.report_source.build_report_from_spec``: the
    ``sdo-report`` command passes it; this package never imports the engine)."""
    ap = _Parser(prog="sdo-report", description="Build a study report (headline, figures, tables, paired stats, "
                 "index.html). Also: `sdo-report paired FILE.csv` (paired statistics of a per-seed CSV; see "
                 "`sdo-report paired --help`).",
                 epilog="Exit codes: 0 built, 1 nothing of that study in the store (the line says what to run), "
                        "2 bad input (one line on stderr).")
    ap.add_argument("spec", nargs="?", help="study spec file (experiments/*.yaml)")
    ap.add_argument("--experiment", metavar="NAME", help="MLflow experiment name instead of a spec")
    ap.add_argument("--tables", metavar="DIR",
                    help="directory with runs.csv [curves.csv spearman.csv roles.csv stages.csv lock.json settings.json]")
    ap.add_argument("--study", metavar="NAME", help="study name (with --tables; default: the directory name)")
    ap.add_argument("--out", metavar="DIR", help="output directory (default reports/<study>)")
    ap.add_argument("--store", metavar="DIR", help="run store directory (default ./runs)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                    help="the spec overrides the runs were made with (as given to sdo-run --set)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the bootstrap and permutation tests (default 0)")
    ap.add_argument("--n-boot", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    ap.add_argument("--force", action="store_true", help="rebuild every figure and table")
    ap.add_argument("--formal", metavar="STAGE", default="formal",
                    help="the formal-kind stage to present as the formal study (paired.json, Fig. 6, Table 5); "
                         "the others, the one named formal included, get sections of their own (default: formal)")
    a = ap.parse_args(list(argv))
    chosen = [x for x in (a.spec, a.experiment, a.tables) if x]
    if len(chosen) != 1:
        ap.error("give exactly one of SPEC, --experiment NAME, --tables DIR (or use `sdo-report paired FILE.csv`)")
    if a.study and not a.tables:
        ap.error("--study needs --tables (a spec or an experiment names its own study)")
    if a.overrides and not a.spec:
        ap.error("--set needs SPEC (it overrides fields of the spec)")
    if a.store and a.tables:
        ap.error("--store does not apply to --tables (the tables are the input)")
    if from_spec is None and not a.tables:
        ap.error("a study report from a spec or an experiment reads the run store: run `sdo-report` "
                 "(python -m sdo.orchestrate.report_cli), or give --tables DIR")
    kw = dict(seed=a.seed, n_boot=a.n_boot, force=a.force, formal_stage=a.formal)
    where = a.tables or a.spec or a.experiment
    try:
        if a.tables:
            tables = StudyTables.from_dir(a.tables)
            study = a.study or Path(a.tables).resolve().name
            out = Path(a.out) if a.out else Path("reports") / study
            res = build_report(tables, out, study=study, provenance={"source": str(a.tables)}, **kw)
        else:
            if a.spec and not Path(a.spec).exists():
                raise FileNotFoundError(f"{a.spec}: no such file")
            res = from_spec(a.spec, a.out, a.store, experiment=a.experiment, overrides=a.overrides, **kw)
    except NothingToReport as e:
        print(str(e), file=sys.stderr)
        return 1
    except (FileNotFoundError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(msg if msg.startswith(str(where)) else f"{where}: {msg}", file=sys.stderr)
        return 2
    if res.kept_previous is not None:
        print(f"report: {res.kept_previous}/index.html kept: this build lacks paired comparisons that report has "
              f"({', '.join(res.lost_comparisons)}); the new build is {res.index_html}")
    else:
        print(f"report: {res.index_html}")
    print(f"built {len(res.built)}, up to date {len(res.skipped)}")
    for m in res.missing:
        print(f"missing: {m}")
    if res.headline is not None:
        print()
        print(res.headline.text(), end="")
    return 0


def main(argv: Sequence[str] | None = None, from_spec: Callable[..., Any] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] == "paired":
            return paired_main(argv[1:])
        return report_main(argv, from_spec)
    except BrokenPipeError:  # e.g. `sdo-report paired f.csv --json | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
