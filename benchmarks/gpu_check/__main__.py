"""`python3 -m benchmarks.gpu_check OUT_DIR ...`: the orchestrator, or with --phase one phase of it."""

import sys

from benchmarks.gpu_check.orchestrate import main

sys.exit(main())
