"""RFC 9457 problem details, the body of every error the API answers with."""

from __future__ import annotations

from pydantic import BaseModel, Field

PROBLEM_JSON = "application/problem+json"


class FieldError(BaseModel):
    loc: list[str | int] = Field(description="path to the offending field, e.g. ['body', 'episodes']")
    field: str = Field(description="the same path as one string, e.g. 'body.targets[0].k'")
    msg: str
    type: str


class ProblemDetail(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[FieldError] | None = None
