"""``python -m dyntex_cl``: the same as the ``dyntex`` console script."""

import sys

from .cli import main

sys.exit(main())
