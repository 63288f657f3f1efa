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
#   bash scripts/gpu_compile_cache.sh keep NAME here, with the two files in gpu_cache/: keeps them in the
#                                               repository's history (as gpu_ckpt_vault.sh keeps
#                                               checkpoints), named in reports/paper_gpu/cache_vault.json
#   bash scripts/gpu_compile_cache.sh restore   here, in a later checkout: writes the newest kept cache
#                                               back to gpu_cache/ (sha256 and size checked)
#
# keep makes two commits on the current branch with git's plumbing (neither the working tree nor the
# index holds the archive): HEAD's tree plus vault/cache/compile_cache.tar.gz, then that commit's
# parent's tree plus the manifest's new entry; the branch moves to the second in one atomic ref update
# (refused if HEAD moved). So every call does not carry the cache (15 MB of a call's 64 MiB), while
# every clone with the history can restore it. Each kept cache adds its size to the history for good:
# keep one again only when the kernels change (a new warp-lang, mujoco or sdo/ physics code).
#
# Both caches are keyed by what they compiled: Warp's by each module's source hash and the GPU
# architecture (sm_90 on both H100 and H200), JAX's by the program, the jax/XLA version and the
# devices' kind. A cache entry that does not match is not used and the kernel compiles as before, so a
# carried cache can only save time, never change what runs. unpack never overwrites a file already
# there. Refusals (no cache to pack, a pack too big for one returned file, a sha256 that does not
# match, a tar that does not read) are one line with exit 2, and unpack then extracts nothing.
set -uo pipefail
die() { echo "error: $*" >&2; exit 2; }
. "$(dirname "$0")/vault_lib.sh" || die "$(dirname "$0")/vault_lib.sh: cannot be read"
WARP_CACHE=${WARP_CACHE_DIR:-$HOME/.cache/warp}
JAX_CACHE=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
SRC=${CACHE_SRC:-gpu_cache}
MAX=${CACHE_MAX_BYTES:-15728640}
MANIFEST=${CACHE_MANIFEST:-reports/paper_gpu/cache_vault.json}
VAULT=vault/cache  # one returned file (the device returns files of at most 16 MiB)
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
keep)
  name=${2:-}
  [ -n "$name" ] || die "usage: gpu_compile_cache.sh keep NAME"
  [[ "$name" =~ ^[A-Za-z0-9._-]+$ ]] || die "NAME '$name': only letters, digits, '.', '_' and '-'"
  git rev-parse -q --verify HEAD > /dev/null 2>&1 || die "$PWD is not a git checkout with a commit"
  f=$SRC/compile_cache.tar.gz
  [ -f "$f" ] || die "$f: no such file (copy the two files pack returned into $SRC/)"
  [ -f "$SRC/compile_cache.sha256" ] || die "$SRC/compile_cache.sha256: no such file"
  (cd "$SRC" && sha256sum -c --quiet compile_cache.sha256 > /dev/null 2>&1) \
    || die "$f: its sha256 is not the one in $SRC/compile_cache.sha256"
  nfiles=$(tar -tzf "$f" 2>/dev/null | grep -vc '/$') || die "$f: not a readable tar.gz"
  why=$(vault_ready "$MANIFEST" "$VAULT") || die "$why"
  sha=$(sha256sum "$f" | cut -d' ' -f1)
  old=$(git rev-parse HEAD)
  prev=$(git show "$old:$MANIFEST" 2>/dev/null || echo '{"kept": []}')
  vault_clash "$prev" "$name" "$sha"
  case $? in 0) ;; 3) die "$MANIFEST: a cache named $name is kept already" ;;
    4) die "$MANIFEST: this cache (sha256 ${sha:0:12}) is kept already" ;; *) die "$MANIFEST: not a cache manifest" ;; esac
  man=$(mktemp)
  trap 'rm -f "$man"' EXIT
  c1=$(vault_stash "$old" "vault: compile cache $name (out of the tree again in the next commit)" \
       "$VAULT/compile_cache.tar.gz=$f") || die "the cache could not be committed"
  python3 -c '
import json, sys, datetime
prev, name, commit, path, sha, size, nfiles = sys.argv[1:8]
m = json.loads(prev)
m["kept"].append({"name": name, "commit": commit, "path": path, "sha256": sha, "bytes": int(size),
                  "files": int(nfiles),
                  "kept_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")})
json.dump(m, sys.stdout, indent=1); sys.stdout.write("\n")
' "$prev" "$name" "$c1" "$VAULT/compile_cache.tar.gz" "$sha" "$(stat -c %s "$f")" "$nfiles" > "$man" \
    || die "$MANIFEST: the new entry could not be written"
  c2=$(vault_publish "$old" "$c1" "$man" "$MANIFEST" "vault: $MANIFEST names compile cache $name, kept in ${c1:0:12}" \
       "gpu_compile_cache keep $name") || die "HEAD moved while keeping; nothing changed"
  echo "kept: compile cache $name, $(stat -c %s "$f") bytes ($nfiles files) in commit ${c1:0:12}; HEAD ${c2:0:12}"
  ;;
restore)
  [ -f "$MANIFEST" ] || die "$MANIFEST: no such file (no compile cache was kept)"
  read -r commit path sha size < <(python3 -c '
import json, sys
try:
    e = json.load(open(sys.argv[1]))["kept"][-1]
    print(e["commit"], e["path"], e["sha256"], e["bytes"])
except (ValueError, KeyError, TypeError, IndexError) as err:
    print(f"bad {err}")
' "$MANIFEST") || true
  [ -n "${sha:-}" ] && [ "$commit" != bad ] || die "$MANIFEST: not a cache manifest, or no entry"
  mkdir -p "$SRC"
  tmp=$SRC/.compile_cache.tmp
  why=$(vault_fetch "$commit" "$path" "$sha" "$size" "$tmp") || die "$MANIFEST: $why"
  mv "$tmp" "$SRC/compile_cache.tar.gz"
  (cd "$SRC" && sha256sum compile_cache.tar.gz > .sha.tmp && mv .sha.tmp compile_cache.sha256)
  echo "restored: compile cache of $commit into $SRC/; carry [\"$SRC\"]  bash scripts/gpu_compile_cache.sh unpack"
  ;;
*) die "usage: gpu_compile_cache.sh pack | unpack | keep NAME | restore" ;;
esac
