"""Write the app's OpenAPI document to openapi/openapi.json, or check that it is current.

python -m service.export_openapi           # regenerate
python -m service.export_openapi --check   # exit 1 when the committed file has drifted
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def document() -> dict[str, Any]:
    from service.main import create_app

    return create_app().openapi()


def render(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m service.export_openapi",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_PATH)
    parser.add_argument("--check", action="store_true", help="compare instead of writing")
    args = parser.parse_args(argv)
    doc = document()
    if args.check:
        try:
            current = json.loads(args.out.read_text())
        except (OSError, ValueError) as exc:
            print(f"{args.out}: cannot read ({exc}); run python -m service.export_openapi", file=sys.stderr)
            return 1
        if current != doc:
            print(f"{args.out} differs from the app; run python -m service.export_openapi", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(render(doc))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
