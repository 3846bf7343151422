"""``python -m service``: the same as ``scanclean serve``."""

from __future__ import annotations

import sys

from service.cli import serve_main

if __name__ == "__main__":
    raise SystemExit(serve_main(sys.argv[1:]))
