#!/usr/bin/env bash
# Freeze a study's code for the GPU calls of later working days (scripts/gpu_call.sh, STUDY_CODE):
#   bash scripts/study_code.sh COMMIT      -> gpu_code/sdo-<12 hex>.tar.gz (git-ignored), and its code version
# The archive is sdo/ exactly as COMMIT holds it; the code version printed is the one its runs carry.
set -euo pipefail
commit=$(git rev-parse --verify "${1:?usage: study_code.sh COMMIT}^{commit}") || { echo "error: $1: not a commit" >&2; exit 2; }
mkdir -p gpu_code
out="gpu_code/sdo-${commit:0:12}.tar.gz"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
git archive "$commit" sdo | tar -xf - -C "$tmp"
(cd "$tmp" && tar --sort=name --mtime='2026-01-01' --owner=0 --group=0 -czf archive.tgz sdo)
mv "$tmp/archive.tgz" "$out.tmp" && mv "$out.tmp" "$out"
cv=$(cd "$tmp" && python3 -c "import sys; sys.path.insert(0, '.'); from sdo.orchestrate.plan import _code_version; print(_code_version('sdo'))")
echo "$out  code version $cv"
