"""The service's own tables (ORM). They share workers.tables.metadata, so that one Alembic
history creates them and the queue's tables together. Every resource row has an owner: the id
of the API key that created it, and every query filters on it."""

from __future__ import annotations

from typing import Any

from sqlalchemy import JSON, Float, ForeignKey, Index, Integer, String
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from workers.tables import metadata


class Base(DeclarativeBase):
    metadata = metadata


class ApiKey(Base):
    """A bearer token, stored as its sha256 only. The key's id is the owner of what it creates."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))  # first characters, to recognise a key in a list
    created_at: Mapped[float] = mapped_column(Float)
    revoked_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class ScenarioRow(Base):
    __tablename__ = "scenarios"
    __table_args__ = (Index(None, "owner", "id"),)

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    owner: Mapped[str] = mapped_column(String(40), ForeignKey("api_keys.id"))
    sha256: Mapped[str] = mapped_column(String(64))
    body: Mapped[dict[str, Any]] = mapped_column(JSON)  # the validated scenario, model_dump(mode="json")
    created_at: Mapped[float] = mapped_column(Float)


class PolicyRow(Base):
    __tablename__ = "policies"
    __table_args__ = (Index(None, "owner", "id"),)

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    owner: Mapped[str] = mapped_column(String(40), ForeignKey("api_keys.id"))
    sha256: Mapped[str] = mapped_column(String(64))  # also the name of its blob (workers.blobs)
    size_bytes: Mapped[int] = mapped_column(Integer)
    filename: Mapped[str | None] = mapped_column(String(255), nullable=True)
    manifest: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[float] = mapped_column(Float)
