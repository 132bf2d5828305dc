import sys

from arms_jax.cli import main

sys.exit(main())
