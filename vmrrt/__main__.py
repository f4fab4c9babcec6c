"""``python -m vmrrt``: the ``vmrrt`` command."""

import sys

from vmrrt.app.cli import main

sys.exit(main())
