"""`python -m pipeline.cli ...` is `s2 ...`."""

import sys

from pipeline.cli import main

sys.exit(main())
