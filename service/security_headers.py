"""Headers on every response that tell a browser what it may do with it: never sniff another
type (nosniff), never frame it (a click-jacking page), send no Referer to other sites (ids in
the path), and, for the dashboard's pages (/ui), load nothing but this server's stylesheet (no
script runs, whatever a stored name or payload holds). The API's docs pages (service.api_docs)
run Swagger UI's scripts, so the dashboard's policy is not theirs."""

from __future__ import annotations

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

# The dashboard has no script, no frame and no third-party anything (service.ui): everything
# else is refused. The charts are inline SVG, styled by the stylesheet.
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; style-src 'self'; img-src 'self' data:; form-action 'self'; "
    "frame-ancestors 'none'; base-uri 'none'"
)
DASHBOARD_PREFIX = "/ui"  # the strict policy is the dashboard's; the API's docs pages run scripts
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "same-origin",
}


class SecurityHeadersMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        dashboard = scope["path"] == DASHBOARD_PREFIX or scope["path"].startswith(DASHBOARD_PREFIX + "/")

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in SECURITY_HEADERS.items():
                    headers.setdefault(name, value)
                if dashboard:
                    headers.setdefault("Content-Security-Policy", CONTENT_SECURITY_POLICY)
            await send(message)

        await self.app(scope, receive, with_headers)
