#!/usr/bin/env bash
# The checkpoint parts a CKPT=1 call of scripts/gpu_call.sh could not bring back (a call returns at
# most 64 MiB): run it as the very next command on the same warm machine, carrying nothing.
# Copies /tmp/ckpt_parts/ckpt.part.NN from the fourth part on into $OUT, with their sha256 sums.
set -uo pipefail
PARTS=${GPU_PARTS_DIR:-/tmp/ckpt_parts}
parts=$(ls "$PARTS"/ckpt.part.* 2>/dev/null | tail -n +4)
[ -n "$parts" ] || { echo "error: no checkpoint parts beyond the third in $PARTS (machine given back?)" | tee "$OUT/error.txt"; exit 3; }
# shellcheck disable=SC2086
cp $parts "$OUT/" && (cd "$PARTS" && sha256sum ckpt.part.*) | tee "$OUT/ckpt_rest.sha256"
