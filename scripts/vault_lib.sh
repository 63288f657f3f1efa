# Sourced by scripts/gpu_ckpt_vault.sh, scripts/gpu_compile_cache.sh and scripts/gpu_policy_vault.sh: keep files in the repository's
# history without the tree ever holding them. Two commits made with git's plumbing and a temporary
# index (the real index and the working tree are not touched):
#   c1=$(vault_stash OLD MESSAGE PATH=FILE ...)   OLD's tree plus each FILE at PATH, parent OLD
#   vault_publish OLD C1 MANFILE MANIFEST MESSAGE REFLOG
#       OLD's tree plus MANFILE at MANIFEST, parent C1; the branch moves to it from OLD in one atomic
#       ref update (fails, changing nothing, if HEAD moved), then MANIFEST in the index and the working
#       tree becomes the committed one (written atomically). Prints the new HEAD.
vault_stash() {
  local old=$1 msg=$2 idx pair; shift 2
  idx=$(mktemp)
  GIT_INDEX_FILE=$idx git read-tree "$old" || { rm -f "$idx"; return 1; }
  for pair in "$@"; do
    GIT_INDEX_FILE=$idx git update-index --add --cacheinfo "100644,$(git hash-object -w "${pair#*=}"),${pair%%=*}" \
      || { rm -f "$idx"; return 1; }
  done
  git commit-tree "$(GIT_INDEX_FILE=$idx git write-tree)" -p "$old" -m "$msg"
  local rc=$?; rm -f "$idx"; return $rc
}

vault_publish() {
  local old=$1 c1=$2 man=$3 manifest=$4 msg=$5 reflog=$6 idx c2
  idx=$(mktemp)
  GIT_INDEX_FILE=$idx git read-tree "$old" \
    && GIT_INDEX_FILE=$idx git update-index --add --cacheinfo "100644,$(git hash-object -w "$man"),$manifest" \
    && c2=$(git commit-tree "$(GIT_INDEX_FILE=$idx git write-tree)" -p "$c1" -m "$msg") \
    || { rm -f "$idx"; return 1; }
  rm -f "$idx"
  git update-ref -m "$reflog" HEAD "$c2" "$old" || return 1
  git reset -q -- "$manifest"
  mkdir -p "$(dirname "$manifest")"
  cp "$man" "$manifest.tmp" && mv "$manifest.tmp" "$manifest"
  echo "$c2"
}

# vault_ready MANIFEST VAULT: whether a keep may start. Fails, printing why in one line, when MANIFEST
# has uncommitted changes or exists untracked, or when VAULT/ is in HEAD's tree.
vault_ready() {
  local manifest=$1 vault=$2
  git diff --quiet HEAD -- "$manifest" 2>/dev/null || { echo "$manifest has uncommitted changes"; return 1; }
  [ ! -e "$manifest" ] || [ -n "$(git ls-tree --name-only HEAD -- "$manifest")" ] \
    || { echo "$manifest is not committed (commit or move it first)"; return 1; }
  [ -z "$(git ls-tree -r --name-only HEAD -- "$vault")" ] || { echo "$vault/ is in HEAD's tree (remove it first)"; return 1; }
}

# vault_clash PREV NAME SHA: exit status 3 when the manifest text PREV names an entry NAME already, 4 when
# one holds a file of sha256 SHA, 5 when PREV is not a manifest ({"kept": [{"name", "sha256"}, ...]}), else 0.
vault_clash() {
  python3 -c '
import json, sys
try:
    kept = json.loads(sys.argv[1])["kept"]
    sys.exit(3 if any(e["name"] == sys.argv[2] for e in kept) else 4 if any(e["sha256"] == sys.argv[3] for e in kept) else 0)
except (ValueError, KeyError, TypeError):
    sys.exit(5)' "$1" "$2" "$3"
}

# vault_fetch COMMIT PATH SHA SIZE DEST: COMMIT's blob at PATH written to DEST, checked against the
# manifest's SHA (sha256) and SIZE (bytes). Fails, printing why in one line and leaving no DEST, when
# COMMIT is not in this clone's history, lacks PATH, or the blob is not the manifest's.
vault_fetch() {
  local commit=$1 path=$2 sha=$3 size=$4 dest=$5
  git cat-file -e "$commit^{commit}" 2>/dev/null \
    || { echo "commit $commit is not in this clone's history (a shallow clone? fetch it first)"; return 1; }
  git cat-file blob "$commit:$path" > "$dest" 2>/dev/null || { rm -f "$dest"; echo "commit $commit has no $path"; return 1; }
  [ "$(sha256sum "$dest" | cut -d' ' -f1)" = "$sha" ] \
    || { rm -f "$dest"; echo "$path in $commit: its sha256 is not the manifest's"; return 1; }
  [ "$(stat -c %s "$dest")" = "$size" ] || { rm -f "$dest"; echo "$path in $commit: its size is not the manifest's"; return 1; }
}
