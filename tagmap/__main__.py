"""``python -m tagmap``: the same as the ``tagmap`` console script."""

import sys

from tagmap.cli import main

sys.exit(main())
