#!/usr/bin/env bash
# Everything a working day of experiments/paper_gpu.yaml needs on this machine before its GPU calls
# (experiments/paper_gpu_plan.md, "How a call is made"), from a fresh checkout with its .venv:
#   bash scripts/paper_gpu_day.sh [STORE_PARENT]      (default /tmp/paper)
# 1. the committed study store (reports/paper_gpu/store.tar.gz) unpacked into STORE_PARENT/runs
#    (refused if STORE_PARENT/runs already holds runs: take those in or move them first);
# 2. the dataset run rebuilt on the CPU by the study's pinned sdo/ (deterministic; its sha256 is checked
#    against the store's);
# 3. gpu_store/store.tar.gz (what the study's calls carry: the store with the dataset);
# 4. gpu_code/ (the study's pinned sdo/: reports/paper_gpu/sdo-<commit>.tar.gz, committed, made by
#    scripts/study_code.sh), the wheels (.whl) and warp-lang
#    staged in 28 MiB chunks (.stage0 .stage1 .stage2), unless they are there already.
# 5. the newest compile cache kept in the history (scripts/gpu_compile_cache.sh keep), to gpu_cache/;
# 6. RESUME=1: the newest checkpoint set kept in the history (scripts/gpu_ckpt_vault.sh), to
#    gpu_ckpt_a/, gpu_ckpt_b/, ..., for a stage too long for one day.
# It prints the day's device calls at the end, in order, each with its carry and command (the stage
# call short, DEADLINE_S of DAY_DEADLINE_S, default 270 s, and repeated; the first
# also takes the smallest checkpoint folder and warp chunk where they fit). PREP_DEVICE=0 leaves out
# the wheels and warp (step 4's last two parts).
set -euo pipefail
cd "$(dirname "$0")/.."
parent=${1:-/tmp/paper}
SPEC=experiments/paper_gpu.yaml
STORE=reports/paper_gpu/store.tar.gz
COMMIT=${STUDY_COMMIT:-d3be9ec}
[ -f "$STORE" ] || { echo "error: $STORE: no such file" >&2; exit 2; }
gzip -t "$STORE" 2>/dev/null || { echo "error: $STORE: not a whole gzip archive" >&2; exit 2; }
if [ -d "$parent/runs" ] && [ -n "$(ls -A "$parent/runs" 2>/dev/null)" ]; then
  echo "error: $parent/runs already holds runs (take them in or move them first)" >&2; exit 2
fi
command -v sdo-run >/dev/null || { echo "error: sdo-run not found (activate .venv: . .venv/bin/activate)" >&2; exit 2; }
mkdir -p "$parent"
tar -xzf "$STORE" -C "$parent"
# the pinned code: gpu_code/ if made already, else the committed copy (a clone without the history
# has no COMMIT to archive), else scripts/study_code.sh
if ! ls gpu_code/sdo-"$COMMIT"*.tar.gz >/dev/null 2>&1; then
  if ls reports/paper_gpu/sdo-"$COMMIT"*.tar.gz >/dev/null 2>&1; then
    mkdir -p gpu_code && cp reports/paper_gpu/sdo-"$COMMIT"*.tar.gz gpu_code/
  else
    bash scripts/study_code.sh "$COMMIT"
  fi
fi
code=$(ls gpu_code/sdo-"$COMMIT"*.tar.gz | head -1)
# the dataset run is rebuilt by the study's pinned sdo/ (its code version is the one the run keys carry,
# whatever this checkout's sdo/ has become since)
pinned=$(mktemp -d)
trap 'rm -rf "$pinned"' EXIT
tar -xzf "$code" -C "$pinned"
PYTHONPATH="$pinned" python3 -P -c "import sys; from sdo.orchestrate.cli import run_main; sys.exit(run_main())" \
  "$SPEC" --only data --store "$parent/runs" --executor inprocess --no-mlflow --no-report > "$pinned/data.log" 2>&1 \
  || { grep -m1 -E "^(failed|error)" "$pinned/data.log" >&2; echo "error: the dataset run failed (sdo-run $SPEC --only data)" >&2; exit 2; }
# the rebuilt dataset must be the file the store's data run recorded
for d in "$parent"/runs/*/; do
  if [ -f "$d/artifacts.json" ] && grep -q '"dataset.npz"' "$d/artifacts.json"; then
    want=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['dataset.npz']['sha256'])" "$d/artifacts.json")
    [ -f "$d/artifacts/dataset.npz" ] || { echo "error: $d: dataset.npz was not rebuilt (is $code the code the store's runs carry?)" >&2; exit 2; }
    have=$(sha256sum "$d/artifacts/dataset.npz" | cut -d' ' -f1)
    [ "$want" = "$have" ] || { echo "error: $d: the rebuilt dataset.npz ($have) is not the store's ($want)" >&2; exit 2; }
  fi
done
mkdir -p gpu_store
# the dataset run's dataset.npz (13 MB) travels in a carry call of its own (gpu_data/KEY.dataset.npz to
# /root/stage/, where gpu_call.sh takes it after checking its sha256): with it, gpu_store beside the
# grown tree no longer fitted one call (2026-12-24: 66.6 MB)
(cd "$parent" && tar --exclude='*/checkpoints/*' --exclude='policy.msgpack' --exclude='.quarantine' \
  --exclude='*/artifacts/dataset.npz' -czf "$OLDPWD/gpu_store/store.tar.gz.tmp" runs)
mv gpu_store/store.tar.gz.tmp gpu_store/store.tar.gz
rm -rf gpu_data && mkdir -p gpu_data
for d in "$parent"/runs/*/; do
  if [ -f "$d/artifacts/dataset.npz" ]; then cp "$d/artifacts/dataset.npz" "gpu_data/$(basename "$d").dataset.npz"; fi
done
if [ "${PREP_DEVICE:-1}" = 1 ]; then  # PREP_DEVICE=0: steps 1-3 only (the tests)
  # every wheel gpu_call.sh imports (scripts/gpu_wheels.sh's set; the device's default set lacks the
  # spec's pydantic and pyyaml, which cost a warm machine on 2026-12-21). WHEELS_CMD: the tests' fetch
  need="mujoco-4 mujoco_core-4 mujoco_mjx- pydantic-2 pydantic_core- annotated_types- typing_inspection- pyyaml-"
  missing() { for w in $need; do ls .whl/"$w"*.whl >/dev/null 2>&1 || printf '%s ' "$w"; done; }
  if [ -n "$(missing)" ]; then
    ${WHEELS_CMD:-bash scripts/gpu_wheels.sh} > /dev/null 2>&1 || true
    [ -z "$(missing)" ] || { echo "error: .whl: no wheel for $(missing)(fetch them with scripts/gpu_wheels.sh)" >&2; exit 2; }
  fi
  # every call of the day must fit: the tree (tracked and untracked, not ignored) plus its carry. The
  # device refused 66.88 MB (2026-12-21), 230 kB under 64 MiB, so a call may carry at most 63 MiB here
  git rev-parse --git-dir > /dev/null 2>&1 || { echo "error: $PWD is not a git checkout (the tree a call carries is git's)" >&2; exit 2; }
  tree=$( { git ls-files -co --exclude-standard -z | xargs -0 -r stat -L -c %s 2>/dev/null || true; } | awk '{s+=$1} END {print s+0}')  # a deleted tracked file does not travel
  limit=$((63 * 1024 * 1024))
  # the wheels go in two calls (.whl_a: MuJoCo's two native wheels, .whl_b: the rest, hard links into
  # .whl): all of them with the tree no longer fit one call (2026-12-21)
  rm -rf .whl_a .whl_b && mkdir -p .whl_a .whl_b
  for f in .whl/*.whl; do case "$f" in *mujoco_core-*|*mujoco_studio-*) ln -f "$f" .whl_a/ ;; *) ln -f "$f" .whl_b/ ;; esac; done
  # warp-lang in chunks as big as fit beside the tree (at most 28 MiB), one call each
  chunk=$(( (limit - tree) / 1048576 )); [ "$chunk" -gt 28 ] && chunk=28
  [ "$chunk" -ge 8 ] || { echo "error: the tracked tree ($tree bytes) leaves under 8 MiB a call for warp-lang's chunks" >&2; exit 2; }
  have=$(stat -c %s .stage0/part.* 2>/dev/null || echo 0)
  if [ "$have" != "$((chunk * 1048576))" ] || ! ls .stage[0-9]*/part.* > /dev/null 2>&1; then
    rm -rf .stage[0-9]*
    CHUNK_MB=$chunk ${STAGE_CMD:-../shared/device/stage.sh warp} > /dev/null  # STAGE_CMD: the tests' stand-in
  fi
  stages=$(ls -d .stage[0-9]* | sort -V)
  # the newest compile cache kept in the history (scripts/gpu_compile_cache.sh keep), to gpu_cache/:
  # the fresh machine's first stage call then loads its kernels instead of compiling them (~80 s)
  cache=
  if [ -f reports/paper_gpu/cache_vault.json ]; then
    bash scripts/gpu_compile_cache.sh restore > /dev/null || exit 2
    cache=gpu_cache
  fi
  for carry in .whl_a .whl_b $stages $cache gpu_data "gpu_store gpu_code"; do
    # shellcheck disable=SC2086
    bytes=$(( tree + $(du -cb $carry | tail -1 | cut -f1) ))
    if [ "$bytes" -gt "$limit" ]; then
      echo "error: the call carrying $carry would send $bytes bytes with the tree ($tree), over 63 MiB" >&2; exit 2
    fi
  done
fi
echo "ready: $(ls "$parent/runs" | wc -l) runs in $parent/runs; gpu_store/store.tar.gz $(du -h gpu_store/store.tar.gz | cut -f1); $code"
# RESUME=1: a stage too long for one day goes on from the checkpoints kept in the history
# (scripts/gpu_ckpt_vault.sh): they are restored to gpu_ckpt_a/, gpu_ckpt_b/, ... and get carry calls,
# and the stage's call restores them (CKPT=1)
ckpts=
if [ "${RESUME:-0}" = 1 ]; then
  bash scripts/gpu_ckpt_vault.sh restore > /dev/null || exit 2
  ckpts=$(ls -d gpu_ckpt_[a-z] | sort)
fi
# RESUME=1 and a pinned sdo/ without pruned.json (d3be9ec): the carried store holds no policy, so the
# resumed stage's finished runs need theirs carried, or gpu_call.sh refuses the stage (2026-12-24
# 15:05, at once on a fresh machine: the day before's had kept them). scripts/resume_policies.py packs
# them from the policy vault into gpu_pol_a/, gpu_pol_b/, ...; each gets a carry call to
# /root/stage/pol/, and the stage call copies them to gpu_policies/ first. RESUME_STAGES=a,b names the
# resumed stages (default: those with a run not done).
pols=
# a day's preparation (PREP_DEVICE=1 or RESUME=1) makes them afresh; PREP_DEVICE=0 alone (the report
# rebuild into another STORE_PARENT) leaves a prepared day's folders alone
if [ "${PREP_DEVICE:-1}" = 1 ] || [ "${RESUME:-0}" = 1 ]; then rm -rf gpu_pol_[a-z]; fi
if [ "${RESUME:-0}" = 1 ] && ! tar -xzOf "$code" sdo/orchestrate/store.py 2>/dev/null | grep -q pruned; then
  pols=$(python3 scripts/resume_policies.py "$parent/runs" "${tree:-0}" "${RESUME_STAGES:-}") || exit 2
fi
# the day's calls, in order: the wheels first (the second set's check imports mujoco), then one call a
# folder; the first call also takes the smallest checkpoint folder and the smallest warp chunk where
# they fit beside .whl_a (2026-12-22: ten calls instead of twelve)
sz() { du -cb "$@" | tail -1 | cut -f1; }
first=(.whl_a); firstcp=()
if [ "${PREP_DEVICE:-1}" = 1 ]; then
  for pick in "$(for d in $ckpts; do echo "$(sz "$d") $d"; done | sort -n | head -1 | cut -d' ' -f2)" \
              "$(for d in $stages; do echo "$(sz "$d") $d"; done | sort -n | head -1 | cut -d' ' -f2)"; do
    [ -n "$pick" ] || continue
    [ $(( tree + $(sz "${first[@]}" "$pick") )) -le "$limit" ] && first+=("$pick")
  done
fi
inlist() { local x=$1; shift; for y in "$@"; do [ "$x" = "$y" ] && return 0; done; return 1; }
for d in "${first[@]:1}"; do case "$d" in gpu_ckpt_*) firstcp+=("$d/ckpt.part.*") ;; *) firstcp+=("$d/part.*") ;; esac; done
carries=$(printf '"%s", ' "${first[@]}"); carries="[${carries%, }]"
cmd1="python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl_a/*.whl"
[ "${#firstcp[@]}" -eq 0 ] || cmd1="$cmd1 && mkdir -p /root/stage && cp ${firstcp[*]} /root/stage/"
echo "device calls, back to back on one warm machine:"
echo "  1. carry $carries   $cmd1 && nvidia-smi --query-gpu=name --format=csv,noheader"
echo '  2. carry [".whl_b"]   python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site_b .whl_b/*.whl && cp -a /tmp/site_b/. /tmp/site/ && PYTHONPATH=/tmp/site python3 -c "import mujoco, mujoco.mjx, pydantic, yaml"'
n=3; for d in ${stages:-.stage0 .stage1 .stage2}; do
  inlist "$d" "${first[@]}" && continue
  printf '  %s. carry ["%s"]  mkdir -p /root/stage && cp %s/part.* /root/stage/\n' "$n" "$d" "$d"; n=$((n + 1))
done
if [ -n "${cache:-}" ]; then
  printf '  %s. carry ["gpu_cache"]  bash scripts/gpu_compile_cache.sh unpack\n' "$n"; n=$((n + 1))
fi
for d in $ckpts; do
  inlist "$d" "${first[@]}" && continue
  printf '  %s. carry ["%s"]  mkdir -p /root/stage && cp %s/ckpt.part.* /root/stage/\n' "$n" "$d" "$d"; n=$((n + 1))
done
for d in $pols; do
  printf '  %s. carry ["%s"]  mkdir -p /root/stage/pol && cp %s/pol.tar.gz /root/stage/pol/%s.tar.gz\n' "$n" "$d" "$d" "$d"; n=$((n + 1))
done
if ls gpu_data/*.dataset.npz > /dev/null 2>&1; then
  printf '  %s. carry ["gpu_data"]  mkdir -p /root/stage && cp gpu_data/*.dataset.npz /root/stage/\n' "$n"; n=$((n + 1))
fi
pre=; [ -z "$pols" ] || pre="mkdir -p gpu_policies && cp /root/stage/pol/*.tar.gz gpu_policies/ && "
# Short stage calls, one after another on the warm machine (2026-12-24: four calls of DEADLINE_S
# 270-355 trained 32 runs; before that, three 510 s calls in a row were taken back and lost whole,
# since a call's files come back only when it ends). Each call goes on from the warm machine's store and
# checkpoints, so a takeback loses one short call; CKPT=1 brings every checkpoint back with it.
# The timeout is a ceiling (only the time used counts): a call ends within DEADLINE_S + GRACE_S of its
# stage's start plus ~30 s of unpacking and packing, and 2026-12-24's call 32 on an H100 took 352 s at
# DEADLINE_S 270 (an evaluation ran into the grace), 8 s short of the old dl + 90. GRACE_S 90 (at least
# 60 with CKPT=1): a stop's way to the next checkpoint and its writes took up to ~50 s of ten runs on
# an H100, and 2026-12-25's call 43 was killed mid-write at GRACE_S 30; so the timeout is dl + 180
dl=${DAY_DEADLINE_S:-270}
al=
# the checkpoints kept last at two steps (a call killed while they were being written, 2026-12-25 call
# 43): the first stage call brings the runs behind up to the others first (gpu_call.sh's ALIGN=1)
if [ -n "$ckpts" ] && python3 - reports/paper_gpu/ckpt_vault.json <<'PY'
import json, re, sys
kept = json.load(open(sys.argv[1])).get("kept") or [{}]
steps = {int(m.group(1)) for c in kept[-1].get("checkpoints", []) if (m := re.search(r"ckpt-(\d+)\.", c))}
sys.exit(0 if len(steps) > 1 else 1)
PY
then
  al="ALIGN=1 "
  echo "  the kept checkpoints are at two steps: the first stage call has ALIGN=1 (later ones need not)"
fi
cat <<TXT
  $n. carry ["gpu_store", "gpu_code"], timeout_s $((dl + 180))
     ${pre}${al}CKPT=1 SKIP_INSTALL=1 SPEC=$SPEC STUDY_CODE=$code DEADLINE_S=$dl GRACE_S=90 bash scripts/gpu_call.sh STAGE[,STAGE]
     again at once, the same, while the allowance holds its timeout and ~60 s more (each call takes in a
     group the one before left at a checkpoint); after any call whose wall.txt names parts left, at once:
     bash scripts/gpu_ckpt_rest.sh (nothing carried)
TXT
echo "then after each call: REST=FILES_AT_OF_REST (if one was made) KEEP=$STORE bash scripts/gpu_take_in.sh FILES_AT $parent CALL_NAME"
