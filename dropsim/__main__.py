"""``python -m dropsim``: the same as the ``dropsim`` command (``dropsim.cli``)."""

import sys

from dropsim.cli import main

sys.exit(main())
