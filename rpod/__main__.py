"""`python -m rpod`: the `rpod` command line."""

import sys

from rpod.cli import main

sys.exit(main())
