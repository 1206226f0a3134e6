"""POST/GET /v1/policies: safetensors bundles, validated by harvest_core before they are
accepted, stored content-addressed in the blob store (harvest_store.blobs: the database by default).
An ONNX graph (field `format=onnx`, or a filename ending in .onnx) is converted into the bundle
it computes by the CLI's own converter (harvest_core.policies.onnx_import) and stored as that
bundle. Nothing uploaded is ever executed.

A policy may carry a name and a version (form fields `name`, `version`; harvest_wire.policy's
rules): one version of a name per API key. The same file uploaded again under its name and
version is the row already there (200); another file under them is a 409."""

from __future__ import annotations

import time
from typing import Annotated, Any, NamedTuple

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Row, select
from sqlalchemy.exc import IntegrityError
from starlette.datastructures import UploadFile as StarletteUploadFile
from starlette.formparsers import MultiPartException

from harvest_core.policies.bundle import ACTION_HEADS, PolicyManifest, read_bundle
from harvest_store.ids import sortable_id
from harvest_wire.policy import (
    MAX_POLICY_NAME_CHARS,
    MAX_POLICY_VERSION_CHARS,
    POLICY_NAME_PATTERN,
    POLICY_VERSION_PATTERN,
    tag_problem,
)
from harvest_wire.schemas import Page, PolicyPublic
from service.deps import CurrentOwner, Services, ServicesDep
from service.errors import Problem, core_errors_at, field_error, problem_responses
from service.quotas import check_storage
from service.routes.common import Cursor, Limit, owned_rows, paginate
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
        name=row.name,
        version=row.version,
        created_at=timestamp(row.created_at),
    )


class PolicyTags(NamedTuple):
    """A policy's name and version as uploaded (None: not given)."""

    name: str | None = None
    version: str | None = None


def check_tags(name: str | None, version: str | None, loc: tuple[str, ...] = ("body",)) -> PolicyTags:
    """The tags, validated (harvest_wire.policy.tag_problem): a 422 naming the field of each bad
    one; a version needs a name (a history is one name's versions).

    Args:
        name: the `name` field as given, or None.
        version: the `version` field as given, or None.
        loc: where the fields are in the request, for the problem's `errors`.

    Returns:
        The tags.

    Raises:
        Problem: 422, naming each field at fault."""
    errors = []
    for tag, value in (("name", name), ("version", version)):
        problem = None if value is None else tag_problem(tag, value)
        if problem is not None:
            errors.append(field_error([*loc, tag], problem, "value_error"))
    if version is not None and name is None:
        errors.append(field_error([*loc, "name"], "a version needs a name", "missing"))
    if errors:
        raise Problem(422, "bad policy tags: " + "; ".join(f"{e.field}: {e.msg}" for e in errors), errors=errors)
    return PolicyTags(name, version)


def _tagged(services: Services, owner: str, tags: PolicyTags) -> Row[Any] | None:
    with services.db.read() as conn:
        return conn.execute(
            select(policies).where(
                policies.c.owner == owner, policies.c.name == tags.name, policies.c.version == tags.version
            )
        ).first()


def _same_tags_problem(found: Row[Any], sha256: str) -> Problem:
    return Problem(
        409,
        f"policy {found.name} version {found.version} is {found.id}, another file (sha256 {found.sha256[:12]}..., "
        f"this one {sha256[:12]}...): upload it under a new version",
    )


UPLOAD_FORMATS = ("safetensors", "onnx")


def accept_policy(
    services: Services,
    owner: str,
    data: bytes,
    filename: str | None,
    upload_format: str = "safetensors",
    action_head: str = "polar_clip",
    tags: PolicyTags = PolicyTags(),
) -> Row[Any]:
    """The row of an upload (store_policy's, whether new or the tags' own already)."""
    return store_policy(services, owner, data, filename, upload_format, action_head, tags)[0]


def store_policy(
    services: Services,
    owner: str,
    data: bytes,
    filename: str | None,
    upload_format: str = "safetensors",
    action_head: str = "polar_clip",
    tags: PolicyTags = PolicyTags(),
) -> tuple[Row[Any], bool]:
    """Validate or convert (BundleError -> 422), store the blob, then the row: a row never
    names a blob that is not on disk. -> (row, created): created False where this file is
    already the policy of these tags (409 where another file is)."""
    limit = services.settings.max_upload_bytes
    with core_errors_at("body", "file"):
        if upload_format == "onnx":
            from harvest_core.policies.onnx_import import onnx_bundle

            bundle, data = onnx_bundle(
                data, action_head=action_head, filename=filename or "model.onnx", max_bytes=limit
            )
        else:
            bundle = read_bundle(data, max_bytes=limit)
    if tags.name is not None:
        found = _tagged(services, owner, tags)
        if found is not None:
            if found.sha256 != bundle.sha256:
                raise _same_tags_problem(found, bundle.sha256)
            return found, False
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
        "name": tags.name,
        "version": tags.version,
    }
    try:
        return insert_row(services.db, policies, values), True
    except IntegrityError:
        # A concurrent upload took these tags first: the same answer as if it had been earlier.
        found = _tagged(services, owner, tags) if tags.name is not None else None
        if found is None:
            raise
        if found.sha256 != bundle.sha256:
            raise _same_tags_problem(found, bundle.sha256) from None
        return found, False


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
                        "name": {
                            "type": "string",
                            "minLength": 1,
                            "maxLength": MAX_POLICY_NAME_CHARS,
                            "pattern": POLICY_NAME_PATTERN,
                            "description": "the policy's name (its history groups its versions)",
                        },
                        "version": {
                            "type": "string",
                            "minLength": 1,
                            "maxLength": MAX_POLICY_VERSION_CHARS,
                            "pattern": POLICY_VERSION_PATTERN,
                            "description": "its version within the name (needs `name`); one file per version",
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
    responses={
        200: {"description": "this file is already the policy of this name and version", "model": PolicyPublic},
        **problem_responses(400, 409, 413, 415, 429),
    },
    openapi_extra=_MULTIPART,
)
async def upload_policy(
    request: Request, owner: CurrentOwner, services: ServicesDep, response: Response
) -> PolicyPublic:
    """Upload a policy bundle, or an ONNX graph to convert into one (multipart/form-data, field
    `file`; fields `format` and `action_head` for ONNX; `name` and `version` tag it)."""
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
            tags = check_tags(_string_field(form, "name"), _string_field(form, "version"))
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
    row, created = await run_in_threadpool(
        store_policy, services, owner, data, filename, upload_format, action_head, tags
    )
    response.headers["Location"] = f"/v1/policies/{row.id}"
    if not created:
        response.status_code = 200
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


def _string_field(form: Any, name: str) -> str | None:
    """A text form field as given (None: absent); a file in its place is a 422 naming it."""
    value = form.get(name)
    if value is None or isinstance(value, str):
        return value
    raise Problem(422, f"field `{name}` must be text, not a file", errors=[field_error(["body", name], "not text")])


NameQuery = Annotated[
    str | None,
    Query(
        min_length=1,
        max_length=MAX_POLICY_NAME_CHARS,
        pattern=POLICY_NAME_PATTERN,
        description="only policies of this name",
    ),
]
VersionQuery = Annotated[
    str | None,
    Query(
        min_length=1,
        max_length=MAX_POLICY_VERSION_CHARS,
        pattern=POLICY_VERSION_PATTERN,
        description="only this version (with `name`)",
    ),
]


@router.get("", name="list_policies", response_model=Page[PolicyPublic])
def list_policies(
    owner: CurrentOwner,
    services: ServicesDep,
    name: NameQuery = None,
    version: VersionQuery = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> Page[PolicyPublic]:
    """This key's policies, newest first; `name` (and `version`) keep those tagged so."""
    tags = check_tags(name, version, ("query",))
    where = [policies.c.name == tags.name] if tags.name is not None else []
    if tags.version is not None:
        where.append(policies.c.version == tags.version)
    rows, next_cursor = paginate(owned_rows(services.db, policies, owner, *where), limit, cursor)
    return Page[PolicyPublic](items=[_public(r) for r in rows], next_cursor=next_cursor)


find_policy = add_list_and_get(router, policies, "policy", "policies", _public, PolicyPublic, with_list=False)
