"""Where uploaded policy files live: a small interface and two stores, both content-addressed
(a file is named by its sha256, so it is written once and never changes).

- `DatabaseBlobs` (the default, HARVEST_BLOB_STORE=database): a row of `policy_blobs`, so that
  workers on other machines need nothing but HARVEST_DATABASE_URL. It still reads files that an
  earlier version stored under HARVEST_DATA_DIR, so an upgrade loses no policy.
- `FileBlobs` (HARVEST_BLOB_STORE=filesystem): files under HARVEST_DATA_DIR, which every API
  process and worker must then share.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from pathlib import Path
from typing import Protocol

from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError

from harvest_store.config import DatabaseSettings
from harvest_store.db import Database
from harvest_store.tables import policy_blobs

_SHA256 = re.compile(r"[0-9a-f]{64}")


class BlobMissing(LookupError):
    """A blob that should be there is not (a deployment problem, not the client's)."""


class BlobStore(Protocol):
    def put(self, sha256: str, data: bytes) -> None:
        """Store `data`, whose sha256 the caller computed, unless it is already there."""

    def get(self, sha256: str) -> bytes:
        """The stored bytes; BlobMissing when there are none."""


def policy_path(data_dir: Path, sha256: str) -> Path:
    if not _SHA256.fullmatch(sha256):
        raise ValueError(f"not a sha256 hex digest: {sha256!r}")
    return Path(data_dir) / "policies" / sha256[:2] / f"{sha256}.safetensors"


class FileBlobs:
    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)

    def put(self, sha256: str, data: bytes) -> None:
        path = policy_path(self.data_dir, sha256)
        if path.exists():
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        # Write beside the target and rename: a reader never sees half a file, and two writers
        # of the same content both end with the same complete file.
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

    def get(self, sha256: str) -> bytes:
        try:
            return policy_path(self.data_dir, sha256).read_bytes()
        except OSError as exc:
            raise BlobMissing(
                f"policy file {sha256} not readable under HARVEST_DATA_DIR={self.data_dir}: {exc.strerror or exc}"
            ) from None


class DatabaseBlobs:
    def __init__(self, db: Database, legacy_dir: Path | None = None) -> None:
        self.db = db
        self.legacy = FileBlobs(legacy_dir) if legacy_dir is not None else None

    def put(self, sha256: str, data: bytes) -> None:
        policy_path(Path("."), sha256)  # the same check of the name as FileBlobs
        with self.db.read() as conn:
            if conn.execute(select(policy_blobs.c.sha256).where(policy_blobs.c.sha256 == sha256)).first() is not None:
                return
        try:
            with self.db.write() as conn:
                conn.execute(
                    insert(policy_blobs).values(sha256=sha256, data=data, size_bytes=len(data), created_at=time.time())
                )
        except IntegrityError:
            pass  # a concurrent upload of the same file stored it first: the same bytes

    def get(self, sha256: str) -> bytes:
        with self.db.read() as conn:
            data = conn.execute(select(policy_blobs.c.data).where(policy_blobs.c.sha256 == sha256)).scalar()
        if data is not None:
            return bytes(data)
        if self.legacy is not None:
            return self.legacy.get(sha256)
        raise BlobMissing(f"policy file {sha256} is not in the database")


def open_blobs(settings: DatabaseSettings, db: Database) -> BlobStore:
    """The blob store HARVEST_BLOB_STORE names, over this process's database."""
    if settings.blob_store == "filesystem":
        return FileBlobs(settings.data_dir)
    return DatabaseBlobs(db, legacy_dir=settings.data_dir)
