"""cartan's command line, runnable from a checkout as ``python cli.py`` (a thin wrapper).

The command line itself lives in :mod:`cartan.cli`; the installed ``cartan`` script and
``python -m cartan`` call the same ``main``.
"""

import sys

from cartan.cli import main

if __name__ == "__main__":
    sys.exit(main())
