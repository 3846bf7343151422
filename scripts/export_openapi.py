"""Write ``openapi.json`` (repo root) from the app: ``python scripts/export_openapi.py [PATH]``.

The committed file is the API contract; ``tests/service/test_openapi.py`` fails when it
drifts from what :func:`service.app.create_app` generates. Never edit it by hand.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from scanclean.service.app import create_app
from scanclean.service.settings import Settings

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "openapi.json"


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document of an app built with default settings."""
    return create_app(Settings()).openapi()


def render() -> str:
    """The document as committed: indented, keys in generation order, final newline."""
    return json.dumps(openapi_document(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str]) -> int:
    """Write the document to ``argv[0]`` (default: the repo's openapi.json)."""
    path = Path(argv[0]) if argv else DEFAULT_PATH
    path.write_text(render(), encoding="utf-8")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
