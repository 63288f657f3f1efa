"""Expert calibration (Sec. 3.6), trajectory-bound prior (Algorithm 1), energy-error analysis (Sec. 4.5)."""
from sdo.prior.analysis import composite_error, energy_error_table, spearman_table, window_energies_and_errors
from sdo.prior.artifacts import ArtifactError
from sdo.prior.build import build_prior, layout_fingerprint, load_prior, save_prior
from sdo.prior.calibrate import Calibration, calibrate, calibrate_dataset, load_calibration, save_calibration
from sdo.prior.types import Prior

__all__ = [
    "ArtifactError", "Calibration", "Prior", "build_prior", "calibrate", "calibrate_dataset", "composite_error",
    "energy_error_table", "layout_fingerprint", "load_calibration", "load_prior", "save_calibration", "save_prior",
    "spearman_table", "window_energies_and_errors",
]
