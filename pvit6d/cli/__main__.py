"""`python -m pvit6d.cli` runs the command line (as `pvit6d` and `python -m pvit6d` do)."""

import sys

from pvit6d.cli import main

sys.exit(main())
