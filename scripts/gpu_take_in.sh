#!/usr/bin/env bash
# Take in what one GPU call of a multi-call study brought back (scripts/gpu_call.sh with CKPT=1):
#   bash scripts/gpu_take_in.sh FROM STORE_PARENT [CALL_NAME]
#   REST=DIR bash scripts/gpu_take_in.sh ...   (DIR: what scripts/gpu_ckpt_rest.sh brought back)
# FROM holds the call's files (store.tar.gz, policies.tar.gz or policies.part.NN with policies.sha256,
# logs.tar.gz, ckpt.part.NN); STORE_PARENT
# is the folder whose runs/ is the local run store. Everything is checked before anything is touched:
# each archive must be whole (gzip -t) and the checkpoint parts must make one tar. Then
#   - the call's store is unpacked over STORE_PARENT/runs (newer run files replace older ones; the
#     dataset and predictor weights the call left out stay),
#   - the call's policies go to gpu_policies/CALL_NAME.tar.gz and are unpacked into the store too,
#   - its logs go to gpu_calls/CALL_NAME/,
#   - its checkpoint parts replace gpu_ckpt/ (they are the newest checkpoint of every run still training),
#   - gpu_store/store.tar.gz is rebuilt from the local store (without checkpoints and policies): what
#     the next call carries.
# All of gpu_policies/, gpu_calls/, gpu_ckpt/ and gpu_store/ are git-ignored.
# KEEP=FILE also writes FILE (e.g. reports/paper_gpu/store.tar.gz, committed): the local store without
# checkpoints, policies, set-aside runs (runs/.quarantine, left out of gpu_store/ too) and the dataset
# run's dataset.npz (which `sdo-run SPEC --only data` rebuilds bit-identically on the CPU), so a new
# checkout holding only what landed continues the same study.
# A call made without CKPT=1 brings its small files back loose (gpu.txt, stages.log, wall.txt): they
# go to gpu_calls/CALL_NAME/ too.
set -euo pipefail
. "$(dirname "$0")/ckpt_lib.sh" || { echo "error: scripts/ckpt_lib.sh: cannot be read" >&2; exit 2; }
from=${1:?usage: gpu_take_in.sh FROM STORE_PARENT [CALL_NAME]}
parent=${2:?usage: gpu_take_in.sh FROM STORE_PARENT [CALL_NAME]}
name=${3:-$(date -u +%Y%m%d-%H%M%S)}
if [ -n "${KEEP:-}" ]; then  # checked before anything is taken in
  { mkdir -p "$(dirname "$(realpath -m "$KEEP")")" && [ -w "$(dirname "$(realpath -m "$KEEP")")" ]; } 2>/dev/null \
    || { echo "error: KEEP=$KEEP: its folder cannot be made or written" >&2; exit 2; }
fi
[ -f "$from/store.tar.gz" ] || { echo "error: $from/store.tar.gz: no such file (the call finished no stage?)" >&2; exit 2; }
# policies too big to come back whole come as policies.part.NN with policies.sha256 (gpu_call.sh):
# joined here into a temporary policies.tar.gz and checked against the call's sha256
pol="$from/policies.tar.gz"
if ls "$from"/policies.part.* > /dev/null 2>&1; then
  [ -f "$from/policies.sha256" ] || { echo "error: $from/policies.part.*: no policies.sha256 beside them" >&2; exit 2; }
  [ ! -f "$pol" ] || { echo "error: $from: both policies.tar.gz and policies.part.* (which call made them?)" >&2; exit 2; }
  joined=$(mktemp -d); trap 'rm -rf "$joined"' EXIT
  cat "$from"/policies.part.* > "$joined/policies.tar.gz"
  [ "$(sha256sum "$joined/policies.tar.gz" | cut -d' ' -f1)" = "$(cut -d' ' -f1 "$from/policies.sha256")" ] \
    || { echo "error: $from/policies.part.*: joined, their sha256 is not the call's (a part missing or torn?)" >&2; exit 2; }
  pol="$joined/policies.tar.gz"
fi
for f in "$from"/*.tar.gz ${joined:+"$pol"}; do
  gzip -t "$f" 2>/dev/null || { echo "error: $f: not a whole gzip archive" >&2; exit 2; }
done
parts=$(ls "$from"/ckpt.part.* ${REST:+"$REST"/ckpt.part.*} 2>/dev/null | awk -F/ '{print $NF" "$0}' | sort -u -k1,1 | cut -d' ' -f2 || true)
sums=$(tar -xzf "$from/logs.tar.gz" -O ./ckpt.sha256 2>/dev/null || true)
if [ -n "$sums" ]; then  # every part the call made, each with its sha256
  want=$(echo "$sums" | wc -l); have=$(echo "$parts" | grep -c part || true)
  [ "$have" -eq "$want" ] || { echo "error: $have of the call's $want checkpoint parts are here (REST=DIR from scripts/gpu_ckpt_rest.sh?)" >&2; exit 2; }
  for f in $parts; do
    echo "$sums" | grep -q "^$(sha256sum "$f" | cut -d' ' -f1)  $(basename "$f")$" \
      || { echo "error: $f: its sha256 is not the call's" >&2; exit 2; }
  done
fi
if [ -n "$parts" ]; then
  # shellcheck disable=SC2086
  ckpt_stream $parts | tar -tf - > /dev/null 2>&1 || { echo "error: $from/ckpt.part.*: the parts do not make one archive" >&2; exit 2; }
fi
mkdir -p "$parent/runs" gpu_policies "gpu_calls/$name" gpu_ckpt gpu_store
tar -xzf "$from/store.tar.gz" -C "$parent"
# a stage killed at its grace (SIGKILL) leaves the driver's stop request, runs/.stop, in the call's store:
# process state, not a result (the next `sdo-run` clears it on start), so it is neither kept nor carried
rm -f "$parent/runs/.stop"
if [ -f "$pol" ]; then
  cp "$pol" "gpu_policies/$name.tar.gz.tmp" && mv "gpu_policies/$name.tar.gz.tmp" "gpu_policies/$name.tar.gz"
  tar -xzf "$pol" -C "$parent"
fi
[ -f "$from/logs.tar.gz" ] && tar -xzf "$from/logs.tar.gz" -C "gpu_calls/$name"
for f in "$from"/*.txt "$from"/*.log "$from"/*.json; do if [ -f "$f" ]; then cp "$f" "gpu_calls/$name/"; fi; done
if [ -n "$parts" ]; then
  tmp=$(mktemp -d)
  # shellcheck disable=SC2086
  cp $parts "$tmp/" && rm -f gpu_ckpt/ckpt.part.* && mv "$tmp"/ckpt.part.* gpu_ckpt/ && rmdir "$tmp"
fi
# pack OUT [EXCLUDE...]: the local store as OUT.tmp (gzip), without checkpoints, set-aside runs and
# the given artifacts. A finished run whose trained policy is left out gets runs/KEY/pruned.json
# ({"policy.msgpack": its sha256}) in the archive: the store counts such a run as done without the
# file (sdo.orchestrate.store, RunDir.pruned), and what needs the policy says it is not there.
pack() {
  local out; out=$(realpath -m "$1"); shift
  local marks; marks=$(mktemp -d)
  python3 - "$parent/runs" "$marks/runs" <<'PY' || { rm -rf "$marks"; return 1; }
import json, sys
from pathlib import Path
src, dst = Path(sys.argv[1]), Path(sys.argv[2])
for art in sorted(src.glob("*/artifacts.json")):
    meta = json.loads(art.read_text()).get("policy.msgpack")
    if isinstance(meta, dict) and isinstance(meta.get("sha256"), str):
        d = dst / art.parent.name
        d.mkdir(parents=True)
        (d / "pruned.json").write_text(json.dumps({"policy.msgpack": meta["sha256"]}, indent=1) + "\n")
PY
  local ex=(--exclude='*/checkpoints/*' --exclude='.quarantine' --exclude='pruned.json' --exclude='runs/.stop')
  for e in "$@"; do ex+=(--exclude="$e"); done
  (cd "$parent" && tar "${ex[@]}" -cf "$out.tar" runs) \
    && { [ ! -d "$marks/runs" ] || tar -rf "$out.tar" -C "$marks" runs; } \
    && gzip -n -c "$out.tar" > "$out.tmp"
  local rc=$?
  rm -rf "$marks" "$out.tar"
  return $rc
}
# the dataset travels in its own carry call (gpu_data/KEY.dataset.npz, scripts/paper_gpu_day.sh)
pack gpu_store/store.tar.gz policy.msgpack dataset.npz || { rm -f gpu_store/store.tar.gz.tmp; echo "error: gpu_store/store.tar.gz: could not write it" >&2; exit 2; }
mv gpu_store/store.tar.gz.tmp gpu_store/store.tar.gz
mkdir -p gpu_data
for d in "$parent"/runs/*/; do
  if [ -f "$d/artifacts/dataset.npz" ]; then
    f="gpu_data/$(basename "$d").dataset.npz"
    cmp -s "$d/artifacts/dataset.npz" "$f" || { cp "$d/artifacts/dataset.npz" "$f.tmp" && mv "$f.tmp" "$f"; }
  fi
done
if [ -n "${KEEP:-}" ]; then
  keep=$(realpath -m "$KEEP")
  pack "$keep" policy.msgpack dataset.npz || { rm -f "$keep.tmp"; echo "error: KEEP=$KEEP: could not write it" >&2; exit 2; }
  mv "$keep.tmp" "$keep"
  echo "kept: $KEEP ($(du -h "$keep" | cut -f1))"
fi
echo "taken in: $name ($(ls "$parent/runs" | wc -l) runs in $parent/runs; $(ls gpu_ckpt/ckpt.part.* 2>/dev/null | wc -l) checkpoint part(s);" \
  "gpu_store/store.tar.gz $(du -h gpu_store/store.tar.gz | cut -f1))"
if [ -n "$parts" ]; then  # gpu_ckpt/ is git-ignored: it does not outlast this checkout
  echo "to keep the checkpoint parts past this checkout: bash scripts/gpu_ckpt_vault.sh keep $name"
fi
