"""``python -m aopi_torch.cli``: the ``aopi`` command."""

import sys

from . import main

sys.exit(main())
