"""The end of ``sdo-run``: build the report (the ``writing`` phase), then the headline — printed last,
opening the report page, and logged on the stage parent runs in MLflow.

``analysis`` (pandas, scipy, matplotlib) is imported here only, so the engine stays import-light.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TextIO

from .store import RunStore


@dataclass
class Outcome:
    report_line: str | None = None  # where the report is, or why it is not there
    headline: object | None = None  # analysis.headline.Headline
    report_dir: str | None = None


def _first_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
    return f"{type(e).__name__}{': ' + msg if msg else ''}"


def study_outcome(spec_path, overrides, st: RunStore, *, report: bool, report_dir: str | os.PathLike | None,
                  tracker=None, stream: TextIO | None = None) -> Outcome:
    """Report (when asked) and headline of a study whose runs are over; never raises (the runs are
    done and safe in the store; this is extra)."""
    out = Outcome()
    sets = "".join(f" --set {o}" for o in overrides or ())
    hint = f"sdo-report {spec_path} --store {st.root}{sets}"
    if report:
        if stream is not None:
            stream.write("writing: the study report (figures, tables, paired statistics)\n")
            stream.flush()
        try:
            from .report_source import build_report_from_spec  # local: pandas/matplotlib (the report) load only once the runs are over

            res = build_report_from_spec(str(spec_path), out_dir=report_dir, store=str(st.root),
                                         overrides=list(overrides or ()))
        except Exception as e:  # noqa: BLE001
            out.report_line = f"report: not built ({_first_line(e)}); later: {hint}"
        else:
            n_missing = len(res.missing)
            if res.kept_previous is not None:
                out.report_line = (f"report: {res.kept_previous}/index.html kept (this build lacks paired "
                                   f"comparisons that report has: {', '.join(res.lost_comparisons)}); "
                                   f"this build: {res.index_html}")
            else:
                out.report_line = f"report: {res.index_html}" + (
                    f" ({n_missing} item(s) missing, listed on the page)" if n_missing else "")
            out.headline = res.headline
            out.report_dir = str(res.out_dir)
    if out.headline is None:
        try:
            from analysis.headline import build_headline  # local: pandas/matplotlib (the report) load only once the runs are over
            from .report_source import collect_study  # local: pandas/matplotlib (the report) load only once the runs are over

            tables, study, _ = collect_study(spec_path=str(spec_path), store=str(st.root), overrides=list(overrides or ()))
            out.headline = build_headline(tables, study)
        except Exception as e:  # noqa: BLE001
            if stream is not None:
                stream.write(f"headline: not available ({_first_line(e)})\n")
    if tracker is not None:
        try:
            if out.headline is not None:
                tracker.log_headline(out.headline)
            if out.report_dir:
                tracker.log_report(out.report_dir)
        except Exception as e:  # noqa: BLE001 - MLflow trouble must not hide the result
            if stream is not None:
                stream.write(f"MLflow: headline/report not logged ({_first_line(e)}); `sdo-run sync {spec_path}` "
                             "syncs the runs\n")
    return out
