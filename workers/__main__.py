"""`python -m workers`: one worker process (what `harvest serve` supervises)."""

import sys

from workers.worker import main

sys.exit(main())
