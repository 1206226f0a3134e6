"""Python client of the harvest API: `HarvestClient(url, token)`; errors in harvest_client.errors."""

from harvest_client.client import TERMINAL, HarvestClient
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
from harvest_client.transport import retry_after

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
