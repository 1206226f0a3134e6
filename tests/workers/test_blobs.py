"""The blob stores: the database one (default) and the filesystem one, and an upgrade's files."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from harvest_store.blobs import BlobMissing, DatabaseBlobs, FileBlobs
from workers.store import JobStore


def test_database_blobs_store_once_and_read_back(store: JobStore, tmp_path: Path) -> None:
    data = b"\x00\x01safetensors-ish" * 1000
    sha = hashlib.sha256(data).hexdigest()
    blobs = DatabaseBlobs(store.db)
    blobs.put(sha, data)
    blobs.put(sha, data)  # content-addressed: a second upload of the same file is a no-op
    assert blobs.get(sha) == data
    with pytest.raises(BlobMissing):
        blobs.get("0" * 64)
    with pytest.raises(ValueError):
        blobs.put("../../etc/passwd", data)


def test_files_stored_by_an_earlier_version_are_still_found(store: JobStore, tmp_path: Path) -> None:
    data = b"uploaded before the upgrade"
    sha = hashlib.sha256(data).hexdigest()
    FileBlobs(tmp_path).put(sha, data)
    assert DatabaseBlobs(store.db, legacy_dir=tmp_path).get(sha) == data
    with pytest.raises(BlobMissing):
        DatabaseBlobs(store.db).get(sha)
