#!/usr/bin/env bash
# Carry a lent machine's compiled kernels to the next fresh machine, so that its first stage call
# trains instead of compiling: Warp's kernel cache (~90 s of mujoco_warp modules on the first call of
# formal_live, 2026-12-21, gpu_calls/call14-20261222/stages.log) and JAX's persistent compilation
# cache (the XLA programs; $JAX_COMPILATION_CACHE_DIR, /tmp/jaxcache in scripts/gpu_call.sh).
#
#   bash scripts/gpu_compile_cache.sh pack      on the lent machine, as its own command after a stage
#                                               call has compiled (nothing carried): writes
#                                               $OUT/compile_cache.tar.gz and $OUT/compile_cache.sha256
#   bash scripts/gpu_compile_cache.sh unpack    on a fresh lent machine, before the stage call, with
#                                               gpu_cache/ (the two files) carried
#
# Both caches are keyed by what they compiled: Warp's by each module's source hash and the GPU
# architecture (sm_90 on both H100 and H200), JAX's by the program, the jax/XLA version and the
# devices' kind. A cache entry that does not match is not used and the kernel compiles as before, so a
# carried cache can only save time, never change what runs. unpack never overwrites a file already
# there. Refusals (no cache to pack, a pack too big for one returned file, a sha256 that does not
# match, a tar that does not read) are one line with exit 2, and unpack then extracts nothing.
set -uo pipefail
die() { echo "error: $*" >&2; exit 2; }
WARP_CACHE=${WARP_CACHE_DIR:-$HOME/.cache/warp}
JAX_CACHE=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
SRC=${CACHE_SRC:-gpu_cache}
MAX=${CACHE_MAX_BYTES:-15728640}  # one returned file (the device returns files of at most 16 MiB)
case "${1:-}" in
pack)
  [ -n "${OUT:-}" ] && [ -d "$OUT" ] || die "\$OUT is not a folder (run this on the lent machine)"
  set -- ; for d in "$WARP_CACHE" "$JAX_CACHE"; do [ -d "$d" ] && set -- "$@" "${d#/}"; done
  [ "$#" -gt 0 ] || die "no compile cache here ($WARP_CACHE, $JAX_CACHE): run it after a stage call on this machine"
  du -sh "${@/#//}" 2>/dev/null
  tmp=$OUT/.compile_cache.tmp
  tar -czf "$tmp" -C / "$@" || { rm -f "$tmp"; die "tar of ${*/#//} failed"; }
  n=$(stat -c %s "$tmp")
  [ "$n" -le "$MAX" ] || { rm -f "$tmp"; die "the compile cache packs to $n bytes, over one returned file's $MAX"; }
  mv "$tmp" "$OUT/compile_cache.tar.gz" && (cd "$OUT" && sha256sum compile_cache.tar.gz > compile_cache.sha256)
  echo "compile cache: $n bytes ($(tar -tzf "$OUT/compile_cache.tar.gz" | grep -vc '/$') files) from ${*/#//}"
  ;;
unpack)
  f=$SRC/compile_cache.tar.gz
  [ -f "$f" ] || die "$f: not carried"
  [ -f "$SRC/compile_cache.sha256" ] || die "$SRC/compile_cache.sha256: not carried"
  (cd "$SRC" && sha256sum -c --quiet compile_cache.sha256 > /dev/null 2>&1) \
    || die "$f: its sha256 is not the one in $SRC/compile_cache.sha256"
  # only the two cache folders, by their paths inside the archive: nothing else is written
  bad=$(tar -tzf "$f" 2>/dev/null | grep -v -e "^${WARP_CACHE#/}\(/\|$\)" -e "^${JAX_CACHE#/}\(/\|$\)" | head -1)
  tar -tzf "$f" > /dev/null 2>&1 || die "$f: not a readable tar.gz"
  [ -z "$bad" ] || die "$f: holds '$bad', outside $WARP_CACHE and $JAX_CACHE"
  tar -xzf "$f" -C / --skip-old-files || die "$f: extracting failed"
  echo "compile cache unpacked: $(tar -tzf "$f" | grep -vc '/$') files into $WARP_CACHE, $JAX_CACHE"
  ;;
*) die "usage: gpu_compile_cache.sh pack | unpack" ;;
esac
