"""`python -m memonav_jax.evaluate`: see `cli.py`."""

import sys

from memonav_jax.evaluate.cli import main

if __name__ == "__main__":
    sys.exit(main())
