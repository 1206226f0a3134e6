"""Headers on every response that tell a browser what it may do with it: never sniff another
type (nosniff), never frame it (a click-jacking page), send no Referer to other sites (ids in
the path), and, for the dashboard's pages (/ui), load nothing but this server's stylesheet (no
script runs, whatever a stored name or payload holds). The API's docs pages (service.api_docs)
run Swagger UI's scripts, so the dashboard's policy is not theirs."""

from __future__ import annotations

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


# As the ASGI messages carry them (lower-case names, bytes), built once.
_RAW_HEADERS = tuple((name.lower().encode(), value.encode()) for name, value in SECURITY_HEADERS.items())
_RAW_CSP = (b"content-security-policy", CONTENT_SECURITY_POLICY.encode())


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
                # Each one unless the response set its own (a set default, as MutableHeaders'
                # setdefault, without re-encoding the names on every response).
                headers = list(message.get("headers", ()))
                present = {name.lower() for name, _ in headers}
                headers += [h for h in (*_RAW_HEADERS, *((_RAW_CSP,) if dashboard else ())) if h[0] not in present]
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, with_headers)
