"""Where a result came from: the `provenance` block every result file records.

    {"code": {commit, dirty, source, source_fingerprint[, reason]},
     "machine": {device, device_kind, platform, device_count, python, versions, host_cpu},
     "configs": {"extract": ..., "downstream": ...}, "dataset_fingerprint": ...,
     "skills_fingerprint": ...[, "missing": {field: why}]}

The commit: `git rev-parse HEAD` and `git status --porcelain` where the tree is a git
checkout (its root holds .git); else DCSL_COMMIT (with DCSL_DIRTY "1" / "0"), which
tools/gpu/gpu_queue.sh and tools/gpu/gpu_study.sh set from the checkout they copy the tree
from; else the stamp file `.provenance_commit` that `stamp()` (`make provenance`) writes in a
checkout (git-ignored: carry it to a machine that gets the tree without .git); else
None, with the reason. `source_fingerprint` hashes the sources themselves (the package,
experiments/, bench/, tools/gpu/, pyproject.toml), so a dirty tree or a copy is still told
apart; a stamp whose fingerprint is not the tree's counts as dirty and says so. The code is read
once per process (the code it imported), at its first call.

The fingerprints are data/provenance.py's (`fingerprint`: a hash of a pytree's leaves,
`json_fingerprint`: of a JSON-able object): the dataset's as its extraction recorded it,
the skills' as a hash of their parameter and config fingerprints (extraction/provenance.py
skills_record).
"""
from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Optional

from dcsl_jax.data.provenance import json_fingerprint

REPO_ROOT = Path(__file__).resolve().parents[1]
STAMP = ".provenance_commit"
ENV_COMMIT, ENV_DIRTY = "DCSL_COMMIT", "DCSL_DIRTY"
SOURCES = ("dcsl_jax/**/*.py", "experiments/*.py", "bench/*.py", "tools/gpu/*.sh", "pyproject.toml")
LIBRARIES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy")
NO_COMMIT = (f"not a git checkout (no .git), no {ENV_COMMIT} in the environment and no "
             f"{STAMP} (`make provenance` writes it in the checkout)")


def source_fingerprint(root: Path = REPO_ROOT) -> str:
    """A hash of the source files under `root` (SOURCES: their paths and bytes)."""
    digest = hashlib.blake2b(digest_size=16)
    files = sorted({p for pattern in SOURCES for p in Path(root).glob(pattern)
                    if p.is_file() and "__pycache__" not in p.parts})
    for path in files:
        digest.update(f"{path.relative_to(root).as_posix()}:{path.stat().st_size};".encode())
        digest.update(path.read_bytes())
    return f"blake2b-128:{digest.hexdigest()}"


def git_state(root: Path = REPO_ROOT) -> Optional[tuple[str, bool]]:
    """(HEAD's commit, whether the tree differs from it) of the checkout whose root is
    `root`, or None where `root` holds no .git or git does not answer. The stamp file
    does not count as a difference."""
    if not (Path(root) / ".git").exists():
        return None
    git = lambda *args: subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                       text=True, timeout=30)
    try:
        head, status = git("rev-parse", "HEAD"), git("status", "--porcelain")
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode or status.returncode:
        return None
    changes = [line for line in status.stdout.splitlines() if line[3:] != STAMP]
    return head.stdout.strip(), bool(changes)


def read_code(root: Path = REPO_ROOT, env=None) -> dict:
    """The code block of the tree at `root` (module docstring): git, else the environment
    `env` (default os.environ), else the stamp file, else no commit with the reason."""
    env = os.environ if env is None else env
    fp = source_fingerprint(root)
    state = git_state(root)
    if state is not None:
        return {"commit": state[0], "dirty": state[1], "source": "git",
                "source_fingerprint": fp}
    if env.get(ENV_COMMIT):
        dirty = {"1": True, "0": False}.get(env.get(ENV_DIRTY, ""))
        return {"commit": env[ENV_COMMIT], "dirty": dirty, "source": ENV_COMMIT,
                "source_fingerprint": fp}
    stamp = Path(root) / STAMP
    if stamp.is_file():
        saved = json.loads(stamp.read_text())
        out = {"commit": saved.get("commit"), "dirty": saved.get("dirty"), "source": STAMP,
               "source_fingerprint": fp}
        if saved.get("source_fingerprint") != fp:
            out.update(dirty=True, reason=f"{STAMP} was written for other sources (the "
                                          "tree changed after it was stamped)")
        return out
    return {"commit": None, "dirty": None, "source": None, "source_fingerprint": fp,
            "reason": NO_COMMIT}


@functools.lru_cache(maxsize=None)
def code_version(root: Path = REPO_ROOT) -> dict:
    """read_code of this process's tree, read once: the code it runs is what it imported
    at its start, not what the tree holds when a long run ends."""
    return read_code(root)


# The instruction-set extensions that change XLA:CPU's code for the same program (vector
# width, fused multiply-add, bf16/AMX units), of those /proc/cpuinfo lists.
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16",
             "amx_bf16", "amx_tile", "asimd", "sve")


def host_cpu(cpuinfo: Optional[str] = None) -> dict:
    """{model, isa} of the host CPU: the first "model name" of /proc/cpuinfo (else
    platform.processor()) and which of ISA_FLAGS its "flags" / "Features" line holds.
    Recorded because XLA:CPU compiles for the host's instruction set: the same program
    on another CPU can round differently, and an RL run, chaotic in its seeds, then
    takes another path (docs/results.md, the eight-seed LayerNorm check)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    return {"model": fields.get("model name") or platform.processor() or None,
            "isa": [f for f in ISA_FLAGS if f in flags]}


def machine() -> dict:
    """The first device (as jax names it, and its kind), the platform and device count,
    Python's and the libraries' versions (None: not installed), and the host CPU
    (host_cpu)."""
    import jax
    device = jax.devices()[0]

    def version(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None
    return {"device": str(device), "device_kind": getattr(device, "device_kind", ""),
            "platform": device.platform, "device_count": jax.device_count(),
            "python": sys.version.split()[0],
            "versions": {name: version(name) for name in LIBRARIES},
            "host_cpu": host_cpu()}


def skills_fingerprint(record: Optional[dict]):
    """The skills' fingerprint from their record (extraction/provenance.skills_record:
    the hash of the networks' leaves and of the skills' Config), one hash of both; a
    population's {method: record} gives {method: fingerprint}; None gives None."""
    if record is None:
        return None
    if "params_fingerprint" not in record:
        return {name: skills_fingerprint(one) for name, one in record.items()}
    return json_fingerprint({"params": record["params_fingerprint"],
                             "config": record["config_fingerprint"]})


def provenance(configs: dict, dataset: Optional[str] = None, skills=None,
               missing: Optional[dict] = None) -> dict:
    """The provenance block of a result: this process's code and machine, `configs`
    ({"extract": ..., "downstream": ...}, as JSON), the dataset's fingerprint and the
    skills' (skills_fingerprint); `missing` says why a fingerprint is None."""
    block = {"code": code_version(), "machine": machine(), "configs": configs,
             "dataset_fingerprint": dataset, "skills_fingerprint": skills}
    if missing:
        block["missing"] = dict(missing)
    return block


def stamp(root: Path = REPO_ROOT) -> Path:
    """Write `<root>/.provenance_commit`: the checkout's commit, whether it is dirty and
    its source fingerprint, for a copy of the tree that has no .git."""
    state = git_state(root)
    if state is None:
        raise ValueError(f"{root}: not a git checkout; nothing to stamp")
    path = Path(root) / STAMP
    path.write_text(json.dumps({"commit": state[0], "dirty": state[1],
                                "source_fingerprint": source_fingerprint(root)}) + "\n")
    return path


__all__ = ["provenance", "code_version", "read_code", "git_state", "source_fingerprint",
           "machine", "skills_fingerprint", "stamp", "STAMP", "ENV_COMMIT", "ENV_DIRTY"]

