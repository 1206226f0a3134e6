"""/docs and /redoc work offline: every script and stylesheet they load is served by harvest."""

from __future__ import annotations

import re
from typing import Any


def test_docs_pages_load_only_local_assets(client: Any) -> None:
    for page in ("/docs", "/redoc"):
        html = client.get(page).text
        urls = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
        assert urls, page
        assert not [u for u in urls if "//" in u], f"{page} loads from another host: {urls}"
        for url in (u for u in urls if u.startswith("/api-docs/")):
            assert client.get(url).status_code == 200, url
    assert client.get("/openapi.json").json()["info"]["title"] == "harvest"
