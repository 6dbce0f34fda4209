"""The README's quickstart commands, run as written and timed: every `make` line of the
Quickstart's bash blocks but `make test` (continuation lines joined), each from the repo root
in a fresh run folder (the command's own --run, removed first so that it runs whole; a
command on the CLI's default folder: remove it by hand first, or it resumes or refuses), its wall
time and the summary lines it printed. Prints a table and writes docs/bench_results/readme_demos_cpu.json,
the file the README's measured claims cite.
    python bench/readme_demos.py [--only extract,downstream] [--keep-runs]
`make test` is timed by CI itself (.ci/run); a demo's claim (relabels, beats both
references on every seed, learns above them) is read off the summary it prints.
"""
from __future__ import annotations

import argparse
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from common import write_results  # noqa: E402

SUMMARY = re.compile(r"(relabel|mean H|H mean|eval \(|reference|beats both|success|"
                     r"skill length)", re.I)


def readme_commands(text: str) -> list[str]:
    """Every `make ...` command of the ```bash blocks of the README's Quickstart section
    (the demos; "Your own data" names files of the reader's), continuation lines joined,
    comments dropped; `make test` left out."""
    out = []
    quickstart = text.split("## Quickstart", 1)[-1].split("\n## ", 1)[0]
    for block in re.findall(r"```bash\n(.*?)```", quickstart, re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split(" # ")[0].split("  #")[0].strip()
            if line.startswith("make ") and not line.startswith("make test"):
                out.append(line)
    return out


def run_folder(command: str) -> Path | None:
    """The run directory the command's --run names (`make -n`), or None where it takes the
    CLI's default (then read back from the `run directory:` line it prints)."""
    dry = subprocess.run(["make", "-n", "--no-print-directory", *shlex.split(command)[1:]],
                         cwd=ROOT, text=True, capture_output=True, check=True).stdout
    line = next(l for l in dry.replace("\\\n", " ").splitlines() if "-m dcsl_jax" in l)
    args = shlex.split(line)
    return ROOT / args[args.index("--run") + 1] if "--run" in args else None


RUN_LINE = re.compile(r"run directory: (\S+)")
OUT = ROOT / "docs" / "bench_results"      # the README's measured claims cite this file


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--only", default="", help="comma-separated words a command must contain")
    p.add_argument("--keep-runs", action="store_true", help="do not remove the run folders first")
    args = p.parse_args()
    words = [w for w in args.only.split(",") if w]
    rows = []
    for command in readme_commands((ROOT / "README.md").read_text()):
        if words and not any(w in command for w in words):
            continue
        run = run_folder(command)
        if run is not None and run.exists() and not args.keep_runs:
            shutil.rmtree(run)
        print(f"$ {command}", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run(command, shell=True, cwd=ROOT, text=True, capture_output=True)
        wall = time.perf_counter() - t0
        said = [l.strip() for l in proc.stdout.splitlines() if SUMMARY.search(l)]
        printed = RUN_LINE.findall(proc.stdout)
        run = run or (ROOT / printed[-1] if printed else None)
        print("\n".join(said[-12:]), flush=True)
        rows.append({"command": command, "wall_s": round(wall, 1), "rc": proc.returncode,
                     "date": time.strftime("%Y-%m-%d", time.gmtime()),
                     "run": str(run.relative_to(ROOT)) if run else None, "summary": said[-12:],
                     "stderr_tail": proc.stderr[-1500:] if proc.returncode else ""})
    failed, rows = failed_and_kept(rows)
    for r in failed:
        print(f"error: `{r['command']}` exited {r['rc']}; its earlier record is kept:\n"
              f"{r['stderr_tail']}", file=sys.stderr)
    runs = merged(OUT / "readme_demos_cpu.json", rows)
    write_results("readme_demos_cpu", [{k: r.get(k) for k in ("command", "wall_s", "rc", "date")}
                                       for r in runs], {"runs": runs}, out_dir=OUT)
    return 1 if failed else 0


def failed_and_kept(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """(the runs that failed, the others): a failed command (an occupied default run
    folder, say) measured nothing the README could cite, so it is reported and left out
    of the record, whose earlier entry for it stays."""
    return [r for r in rows if r["rc"]], [r for r in rows if not r["rc"]]


def merged(path: Path, rows: list[dict]) -> list[dict]:
    """The file's earlier runs with this call's in place of those of the same command (a
    `--only` call re-measures some demos and keeps the others' records, each dated)."""
    import json
    meta = json.loads(path.read_text()).get("meta", {}) if path.exists() else {}
    old = [{"date": meta.get("date"), **r} for r in meta.get("runs", [])]
    mine = {r["command"] for r in rows}
    return [r for r in old if r["command"] not in mine] + rows


if __name__ == "__main__":
    sys.exit(main())
