"""The paper pipeline on our generated data: a row's extractions and downstream cells
(row.py, task.py), the tables and figures drawn from their result files (tables.py,
results.py, skill_usage.py, random_skills.py), the CPU-sized comparison (baselines.py),
the seed sweeps behind docs/results.md (sweep.py) and the paper's own numbers
(numbers.py). Reached as `python -m dcsl_jax paper <command>` (cli.py).

It sits on top of the package: it imports agents/ and extraction/; nothing below imports
it (only dcsl_jax/cli.py, which hands it the `paper` command line).
"""
