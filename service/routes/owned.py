"""The list and get routes of a resource that belongs to one API key (policies, scenarios): one
definition of their paging, their 404 and their OpenAPI shape, made for each resource's router.

Without `from __future__ import annotations` on purpose: the get route's path parameter is
named after the resource (`policy_id`), a name known only when the routes are made, so its
annotation must reach FastAPI as an object, not as a string to resolve in this module."""

from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import APIRouter, Path
from pydantic import BaseModel
from sqlalchemy import Row, Table

from harvest_wire.schemas import Page
from service.deps import CurrentOwner, Services, ServicesDep
from service.errors import problem_responses
from service.routes.common import Cursor, Limit, find_owned, not_found, owned_rows, paginate

PublicModel = TypeVar("PublicModel", bound=BaseModel)

FindFn = Callable[[Services, str, str], Row[Any] | None]


def add_list_and_get(
    router: APIRouter,
    table: Table,
    kind: str,
    plural: str,
    public: Callable[[Row[Any]], PublicModel],
    model: type[PublicModel],
    *,
    with_list: bool = True,
) -> FindFn:
    """GET "" (`list_{plural}`: this key's rows of `table`, newest first, a page at a time) and
    GET "/{kind_id}" (`get_{kind}`: one of them, or a 404) on `router`, each row shown as
    `public(row)`, a `model`. -> find(services, owner, id): the row, or None where this key
    has none with that id (for the routes that refer to one). `with_list=False` leaves the
    list route to the resource's module (one with filters of its own)."""

    def find(services: Services, owner: str, resource_id: str) -> Row[Any] | None:
        return find_owned(services.db, table, owner, resource_id)

    if with_list:
        add_list(router, table, plural, public, model)

    @router.get("/{" + kind + "_id}", name=f"get_{kind}", response_model=model, responses=problem_responses(404))
    def get_resource(
        resource_id: Annotated[str, Path(alias=f"{kind}_id")], owner: CurrentOwner, services: ServicesDep
    ) -> BaseModel:
        row = find(services, owner, resource_id)
        if row is None:
            raise not_found(kind, resource_id)
        return public(row)

    return find


def add_list(
    router: APIRouter,
    table: Table,
    plural: str,
    public: Callable[[Row[Any]], PublicModel],
    model: type[PublicModel],
) -> None:
    """GET "" (`list_{plural}`): this key's rows of `table`, newest first, a page at a time."""

    @router.get(
        "", name=f"list_{plural}", response_model=Page[model], description=f"This key's {plural}, newest first."
    )
    def list_resources(
        owner: CurrentOwner, services: ServicesDep, limit: Limit = 50, cursor: Cursor = None
    ) -> Page[Any]:
        rows, next_cursor = paginate(owned_rows(services.db, table, owner), limit, cursor)
        return Page[model](items=[public(r) for r in rows], next_cursor=next_cursor)  # type: ignore[valid-type]
