#!/usr/bin/env bash
# Take in what one scripts/gpu_call.sh call brought back, on this (CPU) machine:
#   bash scripts/gpu_ingest.sh FILES_AT [--no-sync]
# FILES_AT is the folder the device tool put the call's $OUT files in. This
#   * makes the returned store.tar.gz the committed study store (reports/formal_20m/store.tar.gz, which
#     the next gpu_call.sh continues from),
#   * keeps the trained policies (policies.tar.gz) in the git-ignored gpu_policies/,
#   * copies the benchmark JSONs (ppo_throughput.json -> reports/bench/ppo_throughput.json,
#     ppo_i*.json, ppo_cg_*.json, profile_gpu.jsonl; reeval_*.json -> reports/formal_20m/reeval/gpu_*.json) and the call's gpu.txt / wall.txt / stages.log into
#     reports/formal_20m/calls/<UTC time>/,
#   * syncs the runs into MLflow (./mlflow.db unless MLFLOW_TRACKING_URI is set; --no-sync skips it) and
#     rebuilds reports/formal_20m with sdo-report.
# The engine code version of the study's runs is read from reports/formal_20m/provenance.json unless
# SDO_CODE_VERSION is set. Nothing is half-written: each file is copied to a temporary name first.
set -euo pipefail
if [ $# -lt 1 ] || [ ! -d "$1" ]; then
  echo "error: FILES_AT: give the folder of a call's returned files (got '${1:-}')" >&2; exit 2
fi
SRC=$1; SYNC=1; [ "${2:-}" = "--no-sync" ] && SYNC=0
ROOT=$(cd "$(dirname "$0")/.." && pwd); cd "$ROOT"
put() {  # put SRC DEST: atomic copy
  mkdir -p "$(dirname "$2")"; cp "$1" "$2.tmp.$$" && mv "$2.tmp.$$" "$2"
}
if [ -z "${SDO_CODE_VERSION:-}" ]; then
  SDO_CODE_VERSION=$(python3 -c "import json; print(json.load(open('reports/formal_20m/provenance.json'))['code_version'])")
fi
export SDO_CODE_VERSION
STAMP=$(date -u +%Y%m%dT%H%M%SZ)
CALL=reports/formal_20m/calls/$STAMP
for f in gpu.txt wall.txt stages.log; do [ -f "$SRC/$f" ] && put "$SRC/$f" "$CALL/$f"; done
# trained policies stay on this machine (git-ignored gpu_policies/): committed, they would travel
# with every later call and push it past its 64 MiB
[ -f "$SRC/policies.tar.gz" ] && put "$SRC/policies.tar.gz" "gpu_policies/$STAMP.tar.gz"
[ -f "$SRC/ppo_throughput.json" ] && put "$SRC/ppo_throughput.json" reports/bench/ppo_throughput.json
for f in "$SRC"/ppo_i*.json "$SRC"/ppo_cg_*.json "$SRC"/profile_gpu.jsonl; do [ -f "$f" ] && put "$f" "reports/bench/$(basename "$f")"; done
for f in "$SRC"/reeval_*.json; do [ -f "$f" ] && put "$f" "reports/formal_20m/reeval/gpu_$(basename "$f" | sed 's/^reeval_//')"; done
if [ -f "$SRC/store.tar.gz" ]; then
  tar -tzf "$SRC/store.tar.gz" > /dev/null || { echo "error: $SRC/store.tar.gz: not a readable archive" >&2; exit 2; }
  put "$SRC/store.tar.gz" reports/formal_20m/store.tar.gz
  TMP=$(mktemp -d); trap 'rm -rf "$TMP"' EXIT
  tar -xzf reports/formal_20m/store.tar.gz -C "$TMP"
  if [ "$SYNC" = 1 ]; then sdo-run sync experiments/gpu.yaml --store "$TMP/runs"; fi
  sdo-report experiments/gpu.yaml --store "$TMP/runs" --out reports/formal_20m
  sdo-run status experiments/gpu.yaml --store "$TMP/runs" | tail -8
else
  echo "no store.tar.gz in $SRC: only the call's logs and benchmarks were taken in"
fi
echo "taken in: $CALL (code version ${SDO_CODE_VERSION:0:12}); commit reports/ before the next call"
