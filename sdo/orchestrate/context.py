"""RunContext: what a stage function sees of one run, and the two exceptions it may raise."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .store import Checkpoints, RunDir


class RunFailed(Exception):
    """Raised by a stage when a run cannot succeed (e.g. NaN physics): recorded as failed, not retried."""

    def __init__(self, reason: str):
        self.reason = " ".join(str(reason).split())
        super().__init__(self.reason)


class Interrupted(Exception):
    """Raised by a stage after ``should_stop()`` turned true and it saved a checkpoint."""


@dataclass
class RunContext:
    key: str
    stage: str
    kind: str
    condition: str
    seed: int
    params: dict
    config: dict  # the run's resolved config (JSON), e.g. {"ppo": {...}, "env": {...}, "sdo": {...}}
    cfg: Any  # the same, typed: cfg.ppo is a sdo.config.PPOConfig, ...
    run_dir: Path
    inputs: dict[str, Path | list[Path]]
    rundir: RunDir = field(repr=False, default=None)  # the run's directory in the store
    stop_check: Callable[[], bool] = field(repr=False, default=lambda: False)  # true once a stop was asked
    on_progress: Callable[["RunContext", float, float | None, dict], None] | None = field(repr=False, default=None)
    _last_progress_write: float = field(repr=False, default=0.0)
    resumed_from: int | None = None  # checkpoint step at start (None: fresh)

    @property
    def ckpt(self) -> Checkpoints:
        return self.rundir.ckpt

    def note_attempt(self, **fields) -> None:
        """Record ``fields`` in this attempt's entry of the run's history (status.json)."""
        if self.rundir is not None:
            self.rundir.note_attempt(**fields)

    def attempts(self) -> list[dict]:
        """The run's attempts so far, this one last ([] without a run directory)."""
        return self.rundir.history() if self.rundir is not None else []

    def log_metrics(self, step: int, metrics: dict[str, float]) -> None:
        self.rundir.append_metrics(step, metrics)

    def truncate_metrics(self, step: int | None) -> None:
        """Drop the metrics logged past ``step`` (a run resumed from an earlier checkpoint)."""
        self.rundir.truncate_metrics(step)

    def write_artifact(self, name: str, data: bytes | str | Path, *, log: bool = False) -> Path:
        """Store an artifact atomically (sha256 in artifacts.json); ``log=True`` also sends it to MLflow."""
        return self.rundir.write_artifact(name, data, log=log)

    def artifact_path(self, name: str) -> Path:
        return self.rundir.artifacts_dir / name

    def progress(self, done: float, total: float | None = None, **info) -> None:
        t = time.monotonic()
        if t - self._last_progress_write > 0.5 or (total is not None and done >= total):
            self._last_progress_write = t
            self.rundir.write_progress(done, total, info)
        if self.on_progress is not None:
            self.on_progress(self, done, total, info)

    def should_stop(self) -> bool:
        return bool(self.stop_check())

    def check_stop(self, step: int | None = None, state: Any = None) -> None:
        """If a stop was asked: save ``state`` at ``step`` (when given) and raise Interrupted."""
        if self.should_stop():
            if step is not None and state is not None:
                self.ckpt.save(step, state)
            raise Interrupted(f"run {self.key} stopped at step {step}")
