"""`python -m ssmc_addon <command>`: the command line (see ssmc_addon/cli)."""
import sys

from .cli import main

sys.exit(main())
