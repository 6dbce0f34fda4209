"""One paper cell end to end in one process, timed by phase: the generated dataset, the
extraction of one method, n seeds of the downstream agent with evaluation, and a few small
result files -- dcsl_jax/paper/row.py with one method (same arguments, `--method` for
`--methods`; its docstring says what is written).

    python -m dcsl_jax paper task --task antmaze-medium --out $OUT          # GPU, paper budget
    python -m dcsl_jax paper task --task antmaze-medium --method spirl --out $OUT   # a baseline
    python -m dcsl_jax paper task --task pointmaze-medium --out /tmp/pt --seeds 2 \
        --episodes 64 --extract-steps 300 --extract-set model.hidden=32 --set num_envs=8  # CPU smoke
"""
from __future__ import annotations

import sys

from dcsl_jax.paper import row as paper_row


def main(argv=None) -> int:
    from dcsl_jax.extraction.methods import METHODS
    p = paper_row.parser(__doc__, "task")
    p.add_argument("--method", default="dcsl", choices=list(METHODS),
                   help="the skill method (extraction/methods.py): dcsl, spirl, skimo, bc, ...")
    args, _ = p.parse_known_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--method" in argv:
        i = argv.index("--method")
        del argv[i:i + 2]
    return paper_row.main([*argv, "--methods", args.method])


if __name__ == "__main__":
    sys.exit(main())
