"""``sdo-report``: a study's report from the run store (``sdo-report SPEC``, ``--experiment NAME``), or
analysis alone (``sdo-report --tables DIR``, ``sdo-report paired FILE.csv``; ``analysis.cli``).

The engine's side of the command: it hands ``analysis.cli`` the run-store reader, so ``analysis``
never imports the engine.
"""
from __future__ import annotations

import sys
from typing import Sequence

from analysis import cli as analysis_cli

from .report_source import build_report_from_spec


def main(argv: Sequence[str] | None = None) -> int:
    return analysis_cli.main(argv, from_spec=build_report_from_spec)


if __name__ == "__main__":
    sys.exit(main())
