#!/usr/bin/env bash
# Keep a CKPT=1 call's checkpoint parts in the repository's history, outside the tree that travels
# with every GPU call, so that a 300M-step stage (experiments/paper_gpu_plan.md, "Checkpoints across
# working days") can resume on a later day from a fresh checkout that holds only what landed:
#
#   bash scripts/gpu_ckpt_vault.sh keep CALL_NAME     after scripts/gpu_take_in.sh CALL_NAME
#   bash scripts/gpu_ckpt_vault.sh restore [CALL_NAME]   on a later day (default: the newest kept)
#
# keep: the parts in gpu_ckpt/ (checked against gpu_calls/CALL_NAME/ckpt.sha256 where the call left
# one, and checked to make one tar) become two commits on the current branch, made with git's
# plumbing so that neither the working tree nor the index ever holds them:
#   1. HEAD's tree plus vault/ckpt/ckpt.part.NN (the parts);
#   2. that commit's parent's tree plus reports/paper_gpu/ckpt_vault.json, whose newest entry names
#      commit 1, each part's sha256 and size, and the run checkpoints the parts hold.
# The branch moves to commit 2 in one atomic ref update (refused if HEAD moved meanwhile), so the
# tracked tree never carries the parts (a call's 64 MiB would not hold them) while every clone with
# the history does. Each kept set adds its size (~57 MB for ten runs since the parts are xz-compressed, 2026-12-23; ~83 MB before) to the repository's history
# for good: history is not rewritten to drop superseded sets.
#
# restore: the entry's parts are read back out of its commit (git cat-file), each checked against
# its sha256 and together against tar, then written to gpu_ckpt/ (what scripts/gpu_take_in.sh
# keeps) and, as many parts a folder as fit a call beside the tree (at most two), to gpu_ckpt_a/,
# gpu_ckpt_b/, ... (git-ignored): each of those is
# one call's carry, `mkdir -p /root/stage && cp gpu_ckpt_X/ckpt.part.* /root/stage/`, before the
# stage's own call (scripts/gpu_call.sh reads /root/stage/ckpt.part.*). A clone without that
# commit (a shallow one) is refused with the entry's commit named.
# Every refusal is one line on stderr with exit 2, and leaves gpu_ckpt*/ and the branch as they were.
set -euo pipefail
cd "$(dirname "$0")/.."
MANIFEST=${MANIFEST:-reports/paper_gpu/ckpt_vault.json}
VAULT=vault/ckpt
SRC=gpu_ckpt
die() { echo "error: $*" >&2; exit 2; }
. scripts/vault_lib.sh || die "scripts/vault_lib.sh: cannot be read"
. scripts/ckpt_lib.sh || die "scripts/ckpt_lib.sh: cannot be read"
usage="usage: gpu_ckpt_vault.sh keep CALL_NAME | restore [CALL_NAME]"
cmd=${1:-}
git rev-parse --git-dir > /dev/null 2>&1 || die "$PWD is not a git checkout"

case "$cmd" in
keep)
  name=${2:-}
  [ -n "$name" ] || die "$usage"
  [[ "$name" =~ ^[A-Za-z0-9._-]+$ ]] || die "CALL_NAME '$name': only letters, digits, '.', '_' and '-'"
  git rev-parse -q --verify HEAD > /dev/null || die "the branch has no commit yet"
  why=$(vault_ready "$MANIFEST" "$VAULT") || die "$why"
  if [ -n "$(git ls-tree --name-only HEAD -- "$MANIFEST")" ] \
     && git show "HEAD:$MANIFEST" | python3 -c "import json,sys; sys.exit(0 if any(e['call']==sys.argv[1] for e in json.load(sys.stdin)['kept']) else 1)" "$name"; then
    die "$MANIFEST: call $name is kept already"
  fi
  mapfile -t parts < <(ls "$SRC"/ckpt.part.* 2>/dev/null | sort)
  [ "${#parts[@]}" -gt 0 ] || die "$SRC/ckpt.part.*: no checkpoint parts to keep (take a CKPT=1 call in first)"
  sums="gpu_calls/$name/ckpt.sha256"
  if [ -f "$sums" ]; then
    [ "$(wc -l < "$sums")" -eq "${#parts[@]}" ] \
      || die "$sums lists $(wc -l < "$sums") parts, $SRC/ holds ${#parts[@]}"
    for f in "${parts[@]}"; do
      grep -q "^$(sha256sum "$f" | cut -d' ' -f1)  $(basename "$f")$" "$sums" \
        || die "$f: its sha256 is not the one in $sums"
    done
  fi
  listing=$(ckpt_stream "${parts[@]}" | tar -tf - 2>/dev/null) || die "$SRC/ckpt.part.*: the parts do not make one tar"
  old=$(git rev-parse HEAD)
  man=$(mktemp)
  trap 'rm -f "$man"' EXIT
  # commit 1: HEAD's tree plus the parts
  pairs=(); for f in "${parts[@]}"; do pairs+=("$VAULT/$(basename "$f")=$f"); done
  c1=$(vault_stash "$old" "vault: checkpoint parts of GPU call $name (out of the tree again in the next commit)" "${pairs[@]}") \
    || die "the parts could not be committed"
  # commit 2: HEAD's tree plus the manifest's new entry
  { git show "$old:$MANIFEST" 2>/dev/null || echo '{"kept": []}'; } | python3 -c '
import hashlib, json, os, re, sys, datetime
name, commit, listing = sys.argv[1], sys.argv[2], sys.argv[3]
parts = sys.argv[4:]
m = json.load(sys.stdin)
ckpts = sorted(l for l in listing.splitlines() if re.search(r"/checkpoints/ckpt-\d+\.(bin|npz)$", l))
m["kept"].append({
    "call": name,
    "commit": commit,
    "path": "vault/ckpt",
    "kept_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    "parts": [{"name": os.path.basename(p), "bytes": os.path.getsize(p),
               "sha256": hashlib.sha256(open(p, "rb").read()).hexdigest()} for p in parts],
    "checkpoints": ckpts,
})
json.dump(m, sys.stdout, indent=1)
sys.stdout.write("\n")
' "$name" "$c1" "$listing" "${parts[@]}" > "$man"
  # commit 2: HEAD's tree plus the manifest's new entry; the branch moves to it
  c2=$(vault_publish "$old" "$c1" "$man" "$MANIFEST" "vault: $MANIFEST names the parts of GPU call $name, kept in ${c1:0:12}" \
       "gpu_ckpt_vault keep $name") || die "HEAD moved while keeping; nothing changed"
  echo "kept: ${#parts[@]} part(s), $(du -cb "${parts[@]}" | tail -1 | cut -f1) bytes, $(echo "$listing" | grep -c '/checkpoints/ckpt-' || true) checkpoint(s) in commit ${c1:0:12}; HEAD ${c2:0:12}"
  ;;
restore)
  name=${2:-}
  [ -f "$MANIFEST" ] || die "$MANIFEST: no such file (nothing was kept)"
  plan=$(python3 -c '
import json, sys
path, name = sys.argv[1], sys.argv[2]
try:
    kept = json.load(open(path))["kept"]
except (ValueError, KeyError, TypeError) as e:
    print(f"error: {path}: not a vault manifest ({e})", file=sys.stderr); sys.exit(2)
es = [e for e in kept if not name or e["call"] == name]
if not es:
    print(f"error: {path}: " + (f"no kept call {name}" if name else "no kept call"), file=sys.stderr); sys.exit(2)
e = es[-1]
print(e["commit"], e["path"])
for p in e["parts"]:
    print(p["name"], p["sha256"], p["bytes"])
' "$MANIFEST" "$name") || exit 2
  read -r commit path <<< "$(head -1 <<< "$plan")"
  git cat-file -e "$commit^{commit}" 2>/dev/null \
    || die "$MANIFEST: commit $commit is not in this clone's history (a shallow clone? fetch it first)"
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  while read -r part sha bytes; do
    git cat-file blob "$commit:$path/$part" > "$tmp/$part" 2>/dev/null || die "commit $commit has no $path/$part"
    [ "$(sha256sum "$tmp/$part" | cut -d' ' -f1)" = "$sha" ] || die "$path/$part in $commit: its sha256 is not the manifest's"
    [ "$(stat -c %s "$tmp/$part")" = "$bytes" ] || die "$path/$part in $commit: its size is not the manifest's"
  done < <(tail -n +2 <<< "$plan")
  ckpt_stream "$tmp"/ckpt.part.* | tar -tf - > /dev/null 2>&1 || die "the parts in $commit do not make one tar"
  # all checked: replace gpu_ckpt/ and lay out the carries, as many parts a folder as fit beside the
  # tree in one call (63 MiB, scripts/paper_gpu_day.sh): two while the tree was under ~35 MB, one
  # since (37.3 MB on 2026-12-21); PER_CALL=N sets it
  tree=$( { git ls-files -co --exclude-standard -z | xargs -0 -r stat -L -c %s 2>/dev/null || true; } | awk '{s+=$1} END {print s+0}')
  big=$(stat -c %s "$tmp"/ckpt.part.* | sort -n | tail -1)
  per=${PER_CALL:-$(( (63 * 1048576 - tree) / big ))}
  [ "$per" -ge 1 ] || die "the tree ($tree bytes) leaves no room for a $big-byte checkpoint part in a call's 63 MiB"
  [ "$per" -le 2 ] || per=2
  rm -rf "$SRC" "$SRC"_[a-z]
  mkdir -p "$SRC"
  cp "$tmp"/ckpt.part.* "$SRC/"
  i=0
  for f in "$tmp"/ckpt.part.*; do
    d="${SRC}_$(printf "\\x$(printf %x $((97 + i / per)))")"
    mkdir -p "$d" && mv "$f" "$d/"
    i=$((i + 1))
  done
  echo "restored: $(ls "$SRC"/ckpt.part.* | wc -l) part(s) of $commit into $SRC/; one call each, before the stage's call:"
  for d in "$SRC"_[a-z]; do
    echo "  carry [\"$d\"]  mkdir -p /root/stage && cp $d/ckpt.part.* /root/stage/"
  done
  ;;
*)
  die "$usage"
  ;;
esac
