"""`python -m coop` is the `coop` command."""

from __future__ import annotations

import sys

from coop.cli import main

sys.exit(main())
