"""``python -m qbot_runtime ...`` is the ``qbot`` command."""

import sys

from qbot_runtime.tools.cli import main

sys.exit(main())
