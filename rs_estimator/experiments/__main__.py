"""``python -m rs_estimator.experiments COMMAND``: the same as ``rs-experiment``."""

import sys

from rs_estimator.experiments import main

sys.exit(main())
