"""How every command writes its results: files atomically, JSON to stdout."""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError


def _umask() -> int:
    current = os.umask(0o022)
    os.umask(current)
    return current


def write_atomic(path: str, data: bytes) -> None:
    """Write `data` to `path` whole or not at all (a temporary file renamed over it), with the
    permissions open() would give; HarvestError (one line, exit 2) when it cannot."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
        # mkstemp creates 0600; reports and bundles are meant to be shared: 0666 & ~umask, as open() would.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, target)
    except OSError as exc:
        raise HarvestError(f"cannot write {path!r}: {exc.strerror or exc}") from None


def print_json(obj: Any) -> None:
    """`obj` as indented JSON on stdout; ValueError on a NaN or an infinity."""
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")
