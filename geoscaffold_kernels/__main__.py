"""``python -m geoscaffold_kernels``: the ``geoscaffold`` command."""

import sys

from geoscaffold_kernels.cli import main

if __name__ == "__main__":
    sys.exit(main())
