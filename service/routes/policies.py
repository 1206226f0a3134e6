"""POST/GET /v1/policies: safetensors bundles, validated by harvest_core before they are
accepted, stored content-addressed in the blob store (harvest_store.blobs: the database by default).
An ONNX graph (field `format=onnx`, or a filename ending in .onnx) is converted into the bundle
it computes by the CLI's own converter (harvest_core.policies.onnx_import) and stored as that
bundle. Nothing uploaded is ever executed."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Row
from starlette.datastructures import UploadFile as StarletteUploadFile
from starlette.formparsers import MultiPartException

from harvest_core.policies.bundle import ACTION_HEADS, PolicyManifest, read_bundle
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


UPLOAD_FORMATS = ("safetensors", "onnx")


def accept_policy(
    services: Services,
    owner: str,
    data: bytes,
    filename: str | None,
    upload_format: str = "safetensors",
    action_head: str = "polar_clip",
) -> Row[Any]:
    """Validate or convert (BundleError -> 422), store the blob, then the row: a row never
    names a blob that is not on disk."""
    limit = services.settings.max_upload_bytes
    with core_errors_at("body", "file"):
        if upload_format == "onnx":
            from harvest_core.policies.onnx_import import onnx_bundle

            bundle, data = onnx_bundle(
                data, action_head=action_head, filename=filename or "model.onnx", max_bytes=limit
            )
        else:
            bundle = read_bundle(data, max_bytes=limit)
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
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "a .safetensors bundle (SPEC §5), or an ONNX graph of such a network",
                        },
                        "format": {
                            "type": "string",
                            "enum": list(UPLOAD_FORMATS),
                            "description": "what `file` is; default onnx for a filename ending in .onnx, else "
                            "safetensors",
                        },
                        "action_head": {
                            "type": "string",
                            "enum": list(ACTION_HEADS),
                            "default": "polar_clip",
                            "description": "ONNX only: the head of the bundle it becomes (SPEC §5)",
                        },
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
    """Upload a policy bundle, or an ONNX graph to convert into one (multipart/form-data, field
    `file`; fields `format` and `action_head` for ONNX)."""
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
            upload_format = _text_field(form, "format", UPLOAD_FORMATS, upload_format_of(filename))
            action_head = _text_field(form, "action_head", ACTION_HEADS, "polar_clip")
    except MultiPartException as exc:
        raise Problem(400, f"malformed multipart body: {exc.message}") from None
    if len(data) > limit:
        raise Problem(413, f"policy file over the limit of {limit} bytes")
    if action_head != "polar_clip" and upload_format != "onnx":
        raise Problem(
            422,
            "action_head is for ONNX uploads: a safetensors bundle names its head in its manifest",
            errors=[field_error(["body", "action_head"], "only with format onnx", "value_error")],
        )
    row = await run_in_threadpool(accept_policy, services, owner, data, filename, upload_format, action_head)
    response.headers["Location"] = f"/v1/policies/{row.id}"
    return _public(row)


def upload_format_of(filename: str | None) -> str:
    return "onnx" if (filename or "").lower().endswith(".onnx") else "safetensors"


def _text_field(form: Any, name: str, choices: tuple[str, ...], default: str) -> str:
    """A form field that must be one of `choices` (absent: the default); 422 naming it otherwise."""
    value = form.get(name)
    if value is None:
        return default
    if not isinstance(value, str) or value not in choices:
        shown = value if isinstance(value, str) else "a file"
        raise Problem(
            422,
            f"field `{name}` must be one of {', '.join(choices)}, got {shown[:40]!r}",
            errors=[field_error(["body", name], f"must be one of {', '.join(choices)}", "enum")],
        )
    return value


find_policy = add_list_and_get(router, policies, "policy", "policies", _public, PolicyPublic)
