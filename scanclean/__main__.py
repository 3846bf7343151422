"""``python -m scanclean``: the ``scanclean`` command line (:func:`scanclean.cli.main`)."""

from __future__ import annotations

import sys

from scanclean.cli import main

if __name__ == "__main__":
    sys.exit(main())
