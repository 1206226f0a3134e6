"""POST/GET /v1/policies: safetensors bundles, validated by harvest_core before they are
accepted, stored content-addressed in the blob store (harvest_store.blobs: the database by default).
Nothing uploaded is ever executed."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Row
from starlette.datastructures import UploadFile as StarletteUploadFile
from starlette.formparsers import MultiPartException

from harvest_core.policies.bundle import PolicyManifest, read_bundle
from harvest_store.ids import sortable_id
from harvest_wire.schemas import PolicyPublic
from service.deps import CurrentOwner, Services, ServicesDep
from service.errors import Problem, core_errors_at, field_error, problem_responses
from service.quotas import check_storage
from service.routes.owned import add_list_and_get
from service.tables import insert_row, policies
from service.views import timestamp

router = APIRouter(prefix="/v1/policies", tags=["policies"], responses=problem_responses(401, 422))


def _public(row: Row[Any]) -> PolicyPublic:
    return PolicyPublic(
        id=row.id,
        sha256=row.sha256,
        manifest=PolicyManifest.model_validate(row.manifest),
        size_bytes=row.size_bytes,
        filename=row.filename,
        created_at=timestamp(row.created_at),
    )


def accept_policy(services: Services, owner: str, data: bytes, filename: str | None) -> Row[Any]:
    """Validate (BundleError -> 422), store the blob, then the row: a row never names a blob
    that is not on disk."""
    with core_errors_at("body", "file"):
        bundle = read_bundle(data, max_bytes=services.settings.max_upload_bytes)
    check_storage(services, owner, len(data))
    services.blobs.put(bundle.sha256, data)
    values = {
        "id": sortable_id("po_"),
        "owner": owner,
        "sha256": bundle.sha256,
        "size_bytes": len(data),
        "filename": _clean_filename(filename),
        "manifest": bundle.manifest.model_dump(mode="json"),
        "created_at": time.time(),
    }
    return insert_row(services.db, policies, values)


def _clean_filename(name: str | None) -> str | None:
    if not name:
        return None
    name = "".join(ch for ch in name if ch.isprintable())[-255:]
    return name or None


# Declared by hand: the form is parsed in the handler, after the caller is authenticated, so
# an anonymous client cannot make the server spool an upload.
_MULTIPART = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "description": "one file, and at most 8 parts in all (each other field one part)",
                    "maxProperties": 8,
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "a .safetensors bundle (SPEC §5)"}
                    },
                    # One part per field: a field sent as several parts (an array) would make
                    # more parts than the object has properties, and the parser counts parts.
                    "additionalProperties": {"type": "string"},
                }
            }
        },
    }
}


@router.post(
    "",
    status_code=201,
    name="upload_policy",
    response_model=PolicyPublic,
    responses=problem_responses(400, 413, 415, 429),
    openapi_extra=_MULTIPART,
)
async def upload_policy(
    request: Request, owner: CurrentOwner, services: ServicesDep, response: Response
) -> PolicyPublic:
    """Upload a policy bundle (multipart/form-data, field `file`)."""
    if not request.headers.get("content-type", "").lower().startswith("multipart/form-data"):
        raise Problem(415, "send multipart/form-data with the bundle in the field `file`")
    limit = services.settings.max_upload_bytes
    try:
        async with request.form(max_files=1, max_fields=8) as form:
            upload = form.get("file")
            if not isinstance(upload, StarletteUploadFile):
                raise Problem(
                    422,
                    "the field `file` (a .safetensors bundle) is missing",
                    errors=[field_error(["body", "file"], "Field required", "missing")],
                )
            data = await upload.read(limit + 1)
            filename = upload.filename
    except MultiPartException as exc:
        raise Problem(400, f"malformed multipart body: {exc.message}") from None
    if len(data) > limit:
        raise Problem(413, f"policy file over the limit of {limit} bytes")
    row = await run_in_threadpool(accept_policy, services, owner, data, filename)
    response.headers["Location"] = f"/v1/policies/{row.id}"
    return _public(row)


find_policy = add_list_and_get(router, policies, "policy", "policies", _public, PolicyPublic)
