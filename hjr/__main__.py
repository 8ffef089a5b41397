"""``python -m hjr``."""

import sys

from hjr.main import main

sys.exit(main())
