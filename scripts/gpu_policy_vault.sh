#!/usr/bin/env bash
# Keep a call's trained policies in the repository's history, outside the tree that travels with
# every GPU call (ten formal policies are 7.7 MB compressed; the tree must stay under a call's 64 MiB),
# so that a later checkout can re-evaluate or probe them (scripts/reevaluate.py, the agreement benches):
#
#   bash scripts/gpu_policy_vault.sh keep CALL_NAME [STORE]   after scripts/gpu_take_in.sh CALL_NAME,
#        which leaves the call's policies in gpu_policies/CALL_NAME.tar.gz; with STORE (a run store's
#        folder, e.g. /tmp/paper/runs) every policy is checked against its run's artifacts.json sha256
#   bash scripts/gpu_policy_vault.sh restore CALL_NAME [STORE]  in a later checkout: writes
#        gpu_policies/CALL_NAME.tar.gz back (sha256 and size checked) and, with STORE, extracts the
#        policies into it (only runs/<key>/artifacts/policy.msgpack of runs STORE holds)
#
# Like gpu_ckpt_vault.sh and gpu_compile_cache.sh (scripts/vault_lib.sh): keep makes two commits with
# git's plumbing, HEAD's tree plus vault/policies/CALL_NAME.tar.gz, then that commit's parent's tree
# plus the manifest's (reports/paper_gpu/policy_vault.json) new entry, and moves the branch to the
# second in one atomic ref update. Neither the working tree nor the index ever holds the archive.
# Refusals are one line on stderr with exit 2 and change nothing.
set -uo pipefail
die() { echo "error: $*" >&2; exit 2; }
. "$(dirname "$0")/vault_lib.sh" || die "$(dirname "$0")/vault_lib.sh: cannot be read"
SRC=${POLICY_SRC:-gpu_policies}
MANIFEST=${POLICY_MANIFEST:-reports/paper_gpu/policy_vault.json}
VAULT=vault/policies
cmd=${1:-}; name=${2:-}; store=${3:-}
[ -n "$cmd" ] && [ -n "$name" ] || die "usage: gpu_policy_vault.sh keep CALL_NAME [STORE] | restore CALL_NAME [STORE]"
[[ "$name" =~ ^[A-Za-z0-9._-]+$ ]] || die "CALL_NAME '$name': only letters, digits, '.', '_' and '-'"
[ -z "$store" ] || [ -d "$store" ] || die "STORE $store: no such folder"
[ -z "$store" ] || [ "$(basename "$store")" = runs ] || die "STORE $store: not a run store's runs/ folder"
git rev-parse -q --verify HEAD > /dev/null 2>&1 || die "$PWD is not a git checkout with a commit"

# check_archive FILE [STORE]: every member is runs/<16 hex>/artifacts/policy.msgpack; with STORE, each
# one's sha256 is its run's artifacts.json entry. Prints the number of policies.
check_archive() {
  python3 - "$1" "${2:-}" <<'EOF'
import hashlib, json, re, sys, tarfile
path, store = sys.argv[1], sys.argv[2]
pat = re.compile(r"^runs/([0-9a-f]{16})/artifacts/policy\.msgpack$")
try:
    with tarfile.open(path, "r:gz") as tf:
        members = tf.getmembers()
        if not members:
            sys.exit(f"{path}: holds no policy")
        for m in members:
            k = pat.match(m.name)
            if not k or not m.isfile():
                sys.exit(f"{path}: holds '{m.name}', not a runs/<key>/artifacts/policy.msgpack file")
            if store:
                art = f"{store}/{k.group(1)}/artifacts.json"
                try:
                    want = json.load(open(art))["policy.msgpack"]["sha256"]
                except (OSError, ValueError, KeyError, TypeError):
                    sys.exit(f"{art}: no policy.msgpack sha256 for run {k.group(1)}")
                got = hashlib.sha256(tf.extractfile(m).read()).hexdigest()
                if got != want:
                    sys.exit(f"{path}: run {k.group(1)}'s policy has sha256 {got[:12]}, its artifacts.json says {want[:12]}")
except (tarfile.TarError, OSError, EOFError) as e:
    sys.exit(f"{path}: not a readable tar.gz ({e})")
print(len(members))
EOF
}

case "$cmd" in
keep)
  f=$SRC/$name.tar.gz
  [ -f "$f" ] || die "$f: no such file (scripts/gpu_take_in.sh leaves a call's policies there)"
  n=$(check_archive "$f" "$store" 2>&1) || die "$n"
  why=$(vault_ready "$MANIFEST" "$VAULT") || die "$why"
  sha=$(sha256sum "$f" | cut -d' ' -f1)
  old=$(git rev-parse HEAD)
  prev=$(git show "$old:$MANIFEST" 2>/dev/null || echo '{"kept": []}')
  vault_clash "$prev" "$name" "$sha"
  case $? in 0) ;; 3) die "$MANIFEST: policies named $name are kept already" ;;
    4) die "$MANIFEST: this archive (sha256 ${sha:0:12}) is kept already" ;; *) die "$MANIFEST: not a policy manifest" ;; esac
  man=$(mktemp); trap 'rm -f "$man"' EXIT
  c1=$(vault_stash "$old" "vault: policies of $name (out of the tree again in the next commit)" \
       "$VAULT/$name.tar.gz=$f") || die "the policies could not be committed"
  python3 - "$prev" "$name" "$c1" "$VAULT/$name.tar.gz" "$sha" "$(stat -c %s "$f")" "$f" > "$man" <<'EOF' || die "$MANIFEST: the new entry could not be written"
import datetime, json, sys, tarfile
prev, name, commit, path, sha, size, f = sys.argv[1:8]
m = json.loads(prev)
with tarfile.open(f, "r:gz") as tf:
    runs = sorted(x.name.split("/")[1] for x in tf.getmembers())
m["kept"].append({"name": name, "commit": commit, "path": path, "sha256": sha, "bytes": int(size), "runs": runs,
                  "kept_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")})
json.dump(m, sys.stdout, indent=1); sys.stdout.write("\n")
EOF
  c2=$(vault_publish "$old" "$c1" "$man" "$MANIFEST" "vault: $MANIFEST names the policies of $name, kept in ${c1:0:12}" \
       "gpu_policy_vault keep $name") || die "HEAD moved while keeping; nothing changed"
  echo "kept: $n policies of $name, $(stat -c %s "$f") bytes in commit ${c1:0:12}; HEAD ${c2:0:12}"
  ;;
restore)
  [ -f "$MANIFEST" ] || die "$MANIFEST: no such file (no policies were kept)"
  read -r commit path sha size < <(python3 -c '
import json, sys
try:
    e = [x for x in json.load(open(sys.argv[1]))["kept"] if x["name"] == sys.argv[2]][-1]
    print(e["commit"], e["path"], e["sha256"], e["bytes"])
except (ValueError, KeyError, TypeError, IndexError):
    print("bad")
' "$MANIFEST" "$name") || true
  [ -n "${sha:-}" ] && [ "$commit" != bad ] || die "$MANIFEST: no policies named $name"
  mkdir -p "$SRC"
  tmp=$SRC/.$name.tmp
  why=$(vault_fetch "$commit" "$path" "$sha" "$size" "$tmp") || die "$MANIFEST: $why"
  n=$(check_archive "$tmp" "$store" 2>&1) || { rm -f "$tmp"; die "$n"; }
  mv "$tmp" "$SRC/$name.tar.gz"
  if [ -n "$store" ]; then
    # runs/<key>/... inside the archive; STORE is a store's runs/ folder, so extract one level up
    tar -xzf "$SRC/$name.tar.gz" -C "$store/.." || die "extracting into $store failed"
    echo "restored: $n policies of $name into $SRC/$name.tar.gz and $store"
  else
    echo "restored: $n policies of $name into $SRC/$name.tar.gz"
  fi
  ;;
*) die "usage: gpu_policy_vault.sh keep CALL_NAME [STORE] | restore CALL_NAME [STORE]" ;;
esac
