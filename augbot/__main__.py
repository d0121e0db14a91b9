"""`python -m augbot` is the `augbot` command."""

import sys

from augbot.cli import main

sys.exit(main())
