"""Control layer: MJX imitation env, LocoMuJoCo MimicReward, vmapped PPO, the Sec. 4.4 evaluator.

- ``sdo.control.env``:  ``ImitationEnv``, ``SDOParams``, ``ReferenceArrays``, ``EnvParams``,
  ``kinematic_reference``
- ``sdo.control.mimic``: ``mimic_reward``, ``max_mimic_reward``
- ``sdo.control.ppo``:  ``make_train`` / ``Trainer`` (init, rollout, learn, update: one jittable PPO update)
- ``sdo.control.train_loop``: ``train_many`` (N vmapped runs in checkpointed chunks, failures)
- ``sdo.control.checkpoint``: ``serialize_runner``, ``restore_runner(s)``, ``serialize_policy``,
  ``load_policy``, ``policy_from_runner``
- ``sdo.control.evaluate``: ``evaluate``;  ``sdo.control.rollout_plot``: ``rollout``, ``plot_rollout``

Submodules are imported on use (they pull in jax and mujoco).
"""

import contextlib
import io
import sys as _sys

# MJX probes for NVIDIA Warp when it is imported and prints "Failed to import warp: ..." where warp is
# not installed (every CPU machine, every Ray worker). Our default backend is MJX's JAX one, which
# does not need warp, so the probe runs here with its output captured; the message is kept in
# ``WARP_IMPORT_ERROR`` for code that selects the warp backend to report.
WARP_IMPORT_ERROR: str | None = None


def _quiet_mjx_import() -> None:
    global WARP_IMPORT_ERROR
    if "mujoco.mjx" in _sys.modules:
        return

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            import mujoco.mjx  # noqa: F401  local: the probe itself; MuJoCo loads only when it runs
        except Exception:  # noqa: BLE001 - the real import (and its error) happens where it is used
            pass
    out = buf.getvalue()
    WARP_IMPORT_ERROR = next((ln.strip() for ln in out.splitlines() if "warp" in ln.lower()), None)
    rest = "".join(ln + "\n" for ln in out.splitlines() if "warp" not in ln.lower())
    if rest:
        _sys.stdout.write(rest)


_quiet_mjx_import()
