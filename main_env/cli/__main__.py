"""``python -m main_env.cli``: the ``main-env`` command."""

import sys

from main_env.cli import main

sys.exit(main())
