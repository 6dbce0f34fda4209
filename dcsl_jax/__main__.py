import sys

from dcsl_jax.cli import main

sys.exit(main())
