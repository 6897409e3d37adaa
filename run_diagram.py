#!/usr/bin/env python3
"""`shaping-run` from a checkout: `python run_diagram.py --help` (the code is
in `shaping/run.py`)."""

import sys

from shaping.run import main

if __name__ == "__main__":
    sys.exit(main())
