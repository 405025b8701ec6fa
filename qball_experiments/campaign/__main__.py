"""``python -m qball_experiments.campaign``: the same as ``qball-campaign``."""
import sys

from qball_experiments.campaign.cli import main

sys.exit(main())
