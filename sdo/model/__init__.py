"""High-level predictor: windows, Transformer (Sec. 3.3), refiner (Sec. 3.4), training and inference."""
from sdo.model.train import PredictorBundle, init_params, param_count, predict, predict_chunked, train_predictor
from sdo.model.windows import (
    STD_FLOOR, clip_states, denormalise, make_windows, normalise, split_windows, state_stats, window_counts,
)

__all__ = [
    "PredictorBundle", "init_params", "param_count", "predict", "predict_chunked", "train_predictor",
    "STD_FLOOR", "clip_states", "denormalise", "make_windows", "normalise", "split_windows", "state_stats",
    "window_counts",
]
