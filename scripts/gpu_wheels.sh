#!/usr/bin/env bash
# Fetch every wheel a scripts/gpu_call.sh call needs into the git-ignored .whl/ (carry ".whl" with the
# call; about 30 MB). The GPU image has jax, flax, optax, orbax, numpy, scipy, pandas, matplotlib (with
# pillow) and rich, but none of these, and reaches no registry:
#   MuJoCo / MJX            the physics (../shared/device/wheels.sh's default set)
#   pydantic (+ core, annotated-types, typing-inspection), pyyaml   the spec (sdo.orchestrate.spec)
#   brax, jaxopt, ml-collections, tensorboardx                      bench_ppo.py's Brax peer
# Versions are those of this project's pins where it has one (pyproject.toml).
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
bash ../shared/device/wheels.sh mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-mjx==3.17.0 trimesh \
  pydantic==2.14.4 pydantic-core==2.50.5 annotated-types typing-inspection pyyaml \
  brax==0.14.2 jaxopt ml-collections tensorboardx
