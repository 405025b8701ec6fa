"""``python -m qball_faults.fuzz``: fuzz one endpoint (see :mod:`qball_faults.fuzz.cli`)."""
import sys

from qball_faults.fuzz.cli import main

sys.exit(main())
