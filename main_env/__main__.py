"""``python -m main_env ...`` is ``main-env ...`` (and ``torchrun -m main_env model train``)."""

import sys

from main_env.cli import main

sys.exit(main())
