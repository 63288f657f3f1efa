"""Checksummed, byte-deterministic ``.npz`` artifacts (calibration, prior) with a JSON sidecar.

Layout: a ZIP (stored, fixed 1980-01-01 timestamps, members in sorted order) of ``.npy`` members, one
per array, plus ``__meta__.npy`` holding the JSON metadata as uint8 bytes. The metadata carries
``kind``, ``format`` and ``sha256``: the hash of the canonical content (each array's name, dtype,
shape and bytes in name order, then the metadata JSON without ``sha256``). The same bytes come out
for the same content, so "the artifact is unchanged" can be tested on file bytes. A sidecar
``<path>.json`` repeats the metadata for people and tools; loading needs only the ``.npz``, but if
the sidecar exists its sha256 must agree. Writes are atomic (``sdo.io.atomic_write``).
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from sdo.io import atomic_write

_META = "__meta__"
_DATE = (1980, 1, 1, 0, 0, 0)


class ArtifactError(ValueError):
    """An artifact file is missing, corrupt, of the wrong kind or does not match what loads it."""


def content_sha256(arrays: dict[str, np.ndarray], meta: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    h.update(json.dumps({k: v for k, v in meta.items() if k != "sha256"}, sort_keys=True).encode())
    return h.hexdigest()


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def write_npz(path, arrays: dict[str, np.ndarray], meta: dict, kind: str, fmt: str) -> str:
    """Write the artifact atomically; returns its content sha256."""
    path = Path(path)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, a in arrays.items():
        if a.dtype == object:
            raise ArtifactError(f"{path}: array {k!r} has dtype object; artifacts hold plain arrays only")
    meta = {**meta, "kind": kind, "format": fmt}
    meta["sha256"] = content_sha256(arrays, meta)
    members = {**arrays, _META: np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for name in sorted(members):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_DATE)
            info.external_attr = 0o644 << 16
            z.writestr(info, _npy_bytes(members[name]))
    atomic_write(path, buf.getvalue(), durable=True)
    atomic_write(Path(str(path) + ".json"), (json.dumps(meta, sort_keys=True, indent=1) + "\n").encode(), durable=True)
    return meta["sha256"]


def read_npz(path, kind: str, fmt: str) -> tuple[dict[str, np.ndarray], dict]:
    """Read and verify an artifact; raises :class:`ArtifactError` with the path and the reason."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: no such {kind} artifact")
    try:
        with np.load(path, allow_pickle=False) as z:
            members = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any read failure means a corrupt file
        raise ArtifactError(f"{path}: corrupt {kind} artifact ({type(e).__name__}: {e})") from None
    if _META not in members:
        raise ArtifactError(f"{path}: not an sdo artifact (no {_META} member)")
    try:
        meta = json.loads(members.pop(_META).tobytes().decode())
    except Exception as e:  # noqa: BLE001
        raise ArtifactError(f"{path}: unreadable metadata ({e})") from None
    if meta.get("kind") != kind or meta.get("format") != fmt:
        raise ArtifactError(f"{path}: is a {meta.get('kind')!r} artifact of format {meta.get('format')!r},"
                            f" expected {kind!r} {fmt!r}")
    sha = content_sha256(members, meta)
    if sha != meta.get("sha256"):
        raise ArtifactError(f"{path}: checksum mismatch (stored {meta.get('sha256')}, content {sha}): file is corrupt")
    side = Path(str(path) + ".json")
    if side.is_file():
        try:
            side_sha = json.loads(side.read_text()).get("sha256")
        except Exception as e:  # noqa: BLE001
            raise ArtifactError(f"{side}: unreadable sidecar ({e})") from None
        if side_sha != sha:
            raise ArtifactError(f"{side}: sidecar sha256 {side_sha} does not match {path} ({sha})")
    return members, meta
