"""The suite as CI runs it: a fresh clone of HEAD, `CI=true bash .ci/run` (set-up from the
registries, then the README's test command), timed. Prints a table (the wall time with
set-up, pytest's own time, passed / skipped / failed, and the slowest tests pytest lists)
and writes docs/bench_results/ci_suite_cpu_<date>_<commit>.json.
    python bench/ci_suite.py [--clone-dir /tmp/fresh]
    python bench/ci_suite.py --log LOG --wall-s S --commit REV   # record a run made by hand
The budget (under 30 minutes on CI's 2 cores) is read off the file, never asserted.
"""
from __future__ import annotations

import argparse
import datetime
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from common import write_results  # noqa: E402

# "549 passed, 1 skipped, 13 warnings in 1676.59s (0:27:56)", framed in "=" or not
SUMMARY = re.compile(r"^=*\s*(?P<counts>\d+ \w+[^\n]*?) in (?P<seconds>[0-9.]+)s\b", re.M)
DURATION = re.compile(r"^\s*(?P<s>[0-9.]+)s (?P<when>call|setup|teardown)\s+(?P<test>\S+)",
                      re.M)


def parse_log(text: str) -> dict:
    """{tests_s, passed, skipped, failed, errors, slowest: [{test, when, s}]} of a pytest
    log: its last summary line and its --durations block."""
    found = SUMMARY.findall(text)
    if not found:
        raise ValueError("no pytest summary line in the log (did pytest run?)")
    counts_text, seconds = found[-1]
    counts = {word: int(n) for n, word in re.findall(r"(\d+) (\w+)", counts_text)}
    out = {"tests_s": float(seconds),
           **{k: counts.get(k, 0) for k in ("passed", "skipped", "failed")},
           "errors": counts.get("errors", counts.get("error", 0))}
    out["slowest"] = [{"test": m["test"], "when": m["when"], "s": float(m["s"])}
                      for m in DURATION.finditer(text)]
    return out


def run_fresh(clone_dir: Path) -> tuple[str, float, str]:
    """(log, wall seconds, commit) of `.ci/run` in a fresh clone of HEAD at clone_dir."""
    if clone_dir.exists():
        shutil.rmtree(clone_dir)
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone_dir)], check=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=clone_dir, check=True,
                            capture_output=True, text=True).stdout.strip()
    start = time.perf_counter()
    proc = subprocess.run(["bash", ".ci/run"], cwd=clone_dir, capture_output=True, text=True,
                          env={**os.environ, "CI": "true"})
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        print(proc.stdout[-3000:], proc.stderr[-3000:], sep="\n", file=sys.stderr)
        raise SystemExit(f"error: .ci/run exited {proc.returncode}")
    return proc.stdout + proc.stderr, wall, commit


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clone-dir", type=Path, default=Path("/tmp/dcsl_ci_fresh"))
    p.add_argument("--log", type=Path, help="a finished .ci/run's log, instead of running")
    p.add_argument("--wall-s", type=float, help="with --log: its wall time with set-up")
    p.add_argument("--commit", help="with --log: the commit it ran")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "bench_results")
    args = p.parse_args(argv)
    if args.log:
        if args.wall_s is None or not args.commit:
            p.error("--log needs --wall-s and --commit")
        text, wall, commit = args.log.read_text(), args.wall_s, args.commit
    else:
        text, wall, commit = run_fresh(args.clone_dir)
    result = parse_log(text)
    row = {"commit": commit[:7], "wall_s": round(wall, 1), "wall_min": round(wall / 60, 2),
           "tests_s": result["tests_s"], "setup_s": round(wall - result["tests_s"], 1),
           **{k: result[k] for k in ("passed", "skipped", "failed", "errors")},
           "under_30_min": wall < 30 * 60}
    name = f"ci_suite_cpu_{datetime.date.today().isoformat()}_{commit[:7]}"
    write_results(name, [row], {"commit": commit, "command": "CI=true bash .ci/run",
                                "slowest": result["slowest"]}, out_dir=args.out)
    for s in result["slowest"]:
        print(f"{s['s']:8.1f}s {s['when']:8} {s['test']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
