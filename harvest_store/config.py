"""Where the database and the policy files are: the HARVEST_* settings every process that opens
the store reads (the service and the workers extend them with their own)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class DatabaseSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HARVEST_", extra="ignore")

    database_url: str = "sqlite:///./harvest.db"
    data_dir: Path = Path("./harvest-data")
    # Where uploaded policy files are kept (harvest_store.blobs): in the database by default, so that
    # workers on other machines need only the database URL; "filesystem" keeps them under
    # data_dir, which every API process and worker must then share.
    blob_store: Literal["database", "filesystem"] = "database"
    # A job's lease: a worker that has not renewed it for this long is presumed dead.
    lease_seconds: float = Field(default=30.0, gt=0)
    # SQLite only: how long a writer waits for the lock before giving up.
    sqlite_busy_timeout_seconds: float = Field(default=30.0, gt=0)
