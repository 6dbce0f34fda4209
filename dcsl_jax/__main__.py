import sys

from dcsl_jax.xla_flags import cpu_workaround

cpu_workaround()  # before jax starts (dcsl_jax/xla_flags.py says why)

from dcsl_jax.cli import main  # noqa: E402

sys.exit(main())
