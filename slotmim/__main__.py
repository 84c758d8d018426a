"""`python -m slotmim ...` (and `torchrun -m slotmim ...`) is `slotmim-train ...`."""

import sys

from slotmim.cli import main

sys.exit(main())
