# shellcheck shell=bash
# The checkpoint archive's two ends, sourced by gpu_call.sh, gpu_take_in.sh and gpu_ckpt_vault.sh.
#
# A CKPT=1 call's checkpoints travel as one tar, xz-compressed and split into 15 MiB parts
# (ckpt.part.NN). Ten formal runs' checkpoints are 83 MB as a plain tar (six parts, so three came back
# with the call and three needed scripts/gpu_ckpt_rest.sh on the same warm machine: 2026-12-23 the
# machine went in between and half the checkpoints were lost); compressed they are ~58 MB (70 %,
# networks and Adam state are float32), which fits beside the store in the 64 MiB a call brings back.
# Parts made before compression (plain tar, as kept in the vault until 2026-12-23) still read:
# ckpt_stream tells the two apart by xz's magic bytes.

# ckpt_compress: stdin (a tar) -> stdout, xz at level 6 (xz's own threads where xz is installed,
# Python's lzma module where it is not: the GPU machine's image need not have xz)
ckpt_compress() {
  if command -v xz > /dev/null 2>&1; then
    xz -T0 -6 -c
  else
    python3 -c 'import lzma, shutil, sys
with lzma.open(sys.stdout.buffer, "wb", preset=6) as out:
    shutil.copyfileobj(sys.stdin.buffer, out, 1 << 20)'
  fi
}

# ckpt_stream PART...: the parts joined, as the plain tar they hold (decompressed where they are xz)
ckpt_stream() {
  [ "$#" -gt 0 ] || return 2
  if [ "$(head -c 6 "$1" | od -An -tx1 | tr -d ' \n')" = "fd377a585a00" ]; then
    if command -v xz > /dev/null 2>&1; then
      cat "$@" | xz -dc
    else
      cat "$@" | python3 -c 'import lzma, shutil, sys
with lzma.open(sys.stdin.buffer, "rb") as inp:
    shutil.copyfileobj(inp, sys.stdout.buffer, 1 << 20)'
    fi
  else
    cat "$@"
  fi
}
