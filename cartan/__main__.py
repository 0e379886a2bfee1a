"""``python -m cartan``: the same command line as the installed ``cartan`` script."""

import sys

from .cli import main

sys.exit(main())
