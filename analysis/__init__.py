"""Statistics, figures, tables and reports for SDO studies.

Imports only numpy, scipy, pandas and matplotlib (Agg): it works on any results CSV, without JAX or
MuJoCo.  Figures and the report builder are imported lazily (``analysis.figures``, ``analysis.report``).
"""
from analysis.stats import (
    FamilyResult,
    PairedResult,
    benjamini_hochberg,
    compare_family,
    holm,
    paired_compare,
)

__all__ = ["PairedResult", "FamilyResult", "paired_compare", "compare_family", "holm", "benjamini_hochberg"]
