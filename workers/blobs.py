"""Where uploaded policy files live under HARVEST_DATA_DIR: named by their sha256, so a file is
written once, never changes, and any process with the same data dir finds it."""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

_SHA256 = re.compile(r"[0-9a-f]{64}")


def policy_path(data_dir: Path, sha256: str) -> Path:
    if not _SHA256.fullmatch(sha256):
        raise ValueError(f"not a sha256 hex digest: {sha256!r}")
    return Path(data_dir) / "policies" / sha256[:2] / f"{sha256}.safetensors"


def write_policy(data_dir: Path, sha256: str, data: bytes) -> Path:
    """Atomically store `data` (whose digest the caller computed) unless it is already there."""
    path = policy_path(data_dir, sha256)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write beside the target and rename: a reader never sees half a file, and two writers of
    # the same content both end with the same complete file.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".upload-")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_policy(data_dir: Path, sha256: str) -> bytes:
    return policy_path(data_dir, sha256).read_bytes()
