"""``python -m orca_torch`` is the ``orca-torch`` command."""

import sys

from orca_torch.cli import main

sys.exit(main())
