"""``python -m benchmarks``: every benchmark of this folder, as ``pursuit-replay bench``."""

import sys

from benchmarks import main

sys.exit(main())
