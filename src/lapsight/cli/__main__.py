"""``python -m lapsight.cli``: the same as the ``lapsight`` command."""

import sys

from lapsight.cli import main

sys.exit(main())
