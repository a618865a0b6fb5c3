"""``python -m csnap_lib.train``: see :mod:`csnap_lib.train.cli`."""

import sys

from ..cli import run_cli
from .cli import main

sys.exit(run_cli(main))
