"""`python -m skycell.tools.bench` (what `make bench` runs): see the package's docstring."""

import sys

from skycell.tools.bench import main

sys.exit(main(sys.argv[1:]))
