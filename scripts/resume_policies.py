"""Pack the policies a resumed stage's finished runs need into parts that fit a GPU call.

    python3 scripts/resume_policies.py STORE_RUNS TREE_BYTES [STAGE,STAGE]

The study's pinned sdo/ (d3be9ec) predates runs/KEY/pruned.json: a finished run whose policy is not in
the store it resumes from is set aside as corrupt and trained again, and scripts/gpu_call.sh refuses
such a stage before any GPU time. The carried store holds no policy (0.8 MB a run), so a stage resumed
on a fresh machine needs its finished runs' policies carried too. This takes each from the newest
archive of the policy vault (reports/paper_gpu/policy_vault.json) that holds it, restoring the archive
into gpu_policies/ if it is not there, checks it against its run's artifacts.json sha256, and writes
gpu_pol_a/pol.tar.gz, gpu_pol_b/pol.tar.gz, ... each small enough to travel beside the tree
(TREE_BYTES) within 63 MiB. It prints the folders it wrote, one a line, and nothing if no run needs a
policy. The stages default to those holding a run that is not done. Errors: one line, exit 2.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import subprocess
import sys
import tarfile
from pathlib import Path

LIMIT = 63 * 1024 * 1024
MANIFEST = Path("reports/paper_gpu/policy_vault.json")


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        raise SystemExit("usage: resume_policies.py STORE_RUNS TREE_BYTES [STAGE,STAGE]")
    root, tree = Path(argv[0]), int(argv[1])
    runs = {}
    for st in root.glob("*/status.json"):
        d = st.parent
        try:
            cfg = json.loads((d / "config.json").read_text())
            runs[d.name] = (cfg.get("stage"), json.loads(st.read_text()).get("status"))
        except (OSError, ValueError):
            continue
    stages = set(argv[2].split(",")) if len(argv) == 3 and argv[2] else {g for g, s in runs.values() if s != "done"}
    need = sorted(k for k, (g, s) in runs.items() if g in stages and s == "done")
    if not need:
        return 0
    try:
        kept = json.loads(MANIFEST.read_text())["kept"]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"error: {MANIFEST}: not a policy manifest ({e})")
    got: dict[str, str] = {}
    for e in reversed(kept):
        for k in need:
            if k not in got and k in e.get("runs", []):
                got[k] = e["name"]
    miss = [k for k in need if k not in got]
    if miss:
        raise SystemExit(f"error: {MANIFEST}: no kept policy for {len(miss)} finished run(s) of "
                         f"{','.join(sorted(stages))} (e.g. {miss[0]}); keep them with scripts/gpu_policy_vault.sh")
    blobs: dict[str, tuple[tarfile.TarInfo, bytes]] = {}
    for name in sorted(set(got.values())):
        f = Path(f"gpu_policies/{name}.tar.gz")
        if not f.is_file():
            r = subprocess.run(["bash", "scripts/gpu_policy_vault.sh", "restore", name], capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(r.stderr.strip() or f"error: restoring the policies of {name} failed")
        with tarfile.open(f, "r:gz") as tf:
            for m in tf.getmembers():
                k = m.name.split("/")[1]
                if got.get(k) != name:
                    continue
                data = tf.extractfile(m).read()
                want = json.loads((root / k / "artifacts.json").read_text())["policy.msgpack"]["sha256"]
                if hashlib.sha256(data).hexdigest() != want:
                    raise SystemExit(f"error: {f}: run {k}'s policy is not the one its artifacts.json names")
                blobs[k] = (m, data)
    room = LIMIT - tree
    biggest = max(len(d) for _, d in blobs.values())
    if room < 2 * biggest:
        raise SystemExit(f"error: the tree ({tree} bytes) leaves no room for the policies within 63 MiB")
    per = max(1, int(room * 0.9) // biggest)  # policies barely compress: size parts by the raw bytes
    keys = sorted(blobs)
    n = math.ceil(len(keys) / per)
    for i in range(n):
        d = Path(f"gpu_pol_{chr(97 + i)}")
        d.mkdir(exist_ok=True)
        tmp = d / "pol.tar.gz.tmp"
        with tarfile.open(tmp, "w:gz") as tf:
            for k in keys[i::n]:
                m, data = blobs[k]
                tf.addfile(m, io.BytesIO(data))
        tmp.replace(d / "pol.tar.gz")
        print(d)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except SystemExit as e:
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
            sys.exit(2)
        raise
