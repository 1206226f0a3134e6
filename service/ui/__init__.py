"""The dashboard (/ui): server-rendered pages, SVG charts, cookie sessions."""
