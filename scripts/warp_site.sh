# Sourced by the GPU call scripts (bash): make `import warp` work from /tmp/site on the lent machine.
# warp-lang travels in NCHUNKS (default 3) staged chunks (../shared/device/stage.sh warp): the first
# ones were copied to /root/stage (or $WARP_STAGE) by earlier calls on the same warm machine, the last
# one is carried (.stageN/). Does nothing when warp already imports (a later call on the same machine).
# On failure it writes $OUT/error.txt and returns 3.
warp_site() {
  local site="${WARP_SITE:-/tmp/site}"
  if PYTHONPATH="$site" python3 -c "import warp" 2>/dev/null; then return 0; fi
  local parts n
  # one file per part name, in name order (a chunk may be both in /root/stage and in a .stageN left by an
  # earlier call on the same machine)
  parts=$(ls "${WARP_STAGE:-/root/stage}"/part.* .stage*/part.* 2>/dev/null | awk -F/ '{print $NF" "$0}' | sort -u -k1,1 | cut -d' ' -f2)
  n=$(echo "$parts" | grep -c part || true)
  if [ "$n" -lt "${NCHUNKS:-3}" ]; then
    echo "staged warp chunks gone ($n of ${NCHUNKS:-3}): start again from call 1" | tee "$OUT/error.txt"; return 3
  fi
  # shellcheck disable=SC2086
  cat $parts | python3 -c "import sys,tarfile; tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall(sys.argv[1])" "$site" \
    || { echo "unpacking warp failed" | tee "$OUT/error.txt"; return 3; }
}
