"""Python client of the harvest API: `HarvestClient(url, token)`; errors in harvest_client.errors."""

from harvest_client.client import TERMINAL, HarvestClient, retry_after
from harvest_client.errors import (
    ApiError,
    BadRequest,
    Conflict,
    HarvestClientError,
    InvalidRequest,
    NotFound,
    PayloadTooLarge,
    ServerError,
    TransportError,
    Unauthorized,
    UnsupportedMediaType,
    WaitTimeout,
)

__all__ = [
    "TERMINAL",
    "ApiError",
    "BadRequest",
    "Conflict",
    "HarvestClient",
    "HarvestClientError",
    "InvalidRequest",
    "NotFound",
    "PayloadTooLarge",
    "ServerError",
    "TransportError",
    "Unauthorized",
    "UnsupportedMediaType",
    "WaitTimeout",
    "retry_after",
]
