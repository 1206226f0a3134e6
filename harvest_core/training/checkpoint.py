"""Training checkpoints: everything needed to continue a run bit for bit.

Written with torch.save and read with torch.load(weights_only=True): the file holds only
tensors and plain containers/numbers/strings, and weights_only refuses anything else, so a
checkpoint cannot run code even if it were swapped. Checkpoints are the trainer's own files;
policies that leave the trainer are SPEC §5 safetensors bundles.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from harvest_core.errors import HarvestError

CHECKPOINT_VERSION = 1


class CheckpointError(HarvestError, ValueError):
    """A checkpoint that cannot be read or continued (the message says why)."""


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Atomic write (temporary file + rename), so an interrupted run never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"version": CHECKPOINT_VERSION, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist") from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise CheckpointError(f"cannot read checkpoint {str(path)!r}: {exc}") from None
    if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{str(path)!r} is not a harvest training checkpoint (version {CHECKPOINT_VERSION})")
    return payload
