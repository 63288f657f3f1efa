#!/usr/bin/env bash
# The checkpoint parts a CKPT=1 call of scripts/gpu_call.sh could not bring back (a call returns at
# most 8 files and 64 MiB): run it as the very next command on the same warm machine, carrying nothing.
# Copies the parts of /tmp/ckpt_parts/ckpt.part.NN that the call did not send (it lists those it sent
# in /tmp/ckpt_parts/sent; without that list, parts made before it: from the fourth part on) into
# $OUT, with their sha256 sums.
set -uo pipefail
PARTS=${GPU_PARTS_DIR:-/tmp/ckpt_parts}
all=$(ls "$PARTS"/ckpt.part.* 2>/dev/null)
[ -n "$all" ] || { echo "error: no checkpoint parts in $PARTS (machine given back?)" | tee "$OUT/error.txt"; exit 3; }
if [ -f "$PARTS/sent" ]; then
  parts=$(for f in $all; do grep -qx "$(basename "$f")" "$PARTS/sent" || echo "$f"; done)
  [ -n "$parts" ] || { echo "all $(echo "$all" | wc -l) checkpoint part(s) came back with the call: nothing to send"; exit 0; }
else
  parts=$(echo "$all" | tail -n +4)
  [ -n "$parts" ] || { echo "error: no checkpoint parts beyond the third in $PARTS (machine given back?)" | tee "$OUT/error.txt"; exit 3; }
fi
# shellcheck disable=SC2086
cp $parts "$OUT/" && (cd "$PARTS" && sha256sum ckpt.part.*) | tee "$OUT/ckpt_rest.sha256"
