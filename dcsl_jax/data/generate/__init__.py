"""Offline dataset generators: a name -> a seeded function that writes a D4RL-layout file.

The registry is lazy on purpose: `GENERATORS` names a module and a function as strings, so
importing this package (as every `load_dataset` call does) imports no simulator.
`generate(name, path, ...)` runs one and writes its file atomically with the generic
metadata; `ensure_dataset(name, ...)` is the cache in front of it. The generator contract
(`generate(*, episodes, seed, progress, **kwargs) -> (arrays, metadata)`, deterministic in
`seed`): docs/data.md, "Generators".
"""
from __future__ import annotations

import datetime as _dt
import importlib
import inspect
import os
from pathlib import Path
from typing import Any

from dcsl_jax.tasks import BACKENDS, generators

# name -> (module, function, kwargs); one row per task of dcsl_jax/tasks.py with a generator
GENERATORS: dict[str, tuple[str, str, dict[str, Any]]] = generators()


class UnknownGeneratorError(ValueError):
    """A dataset name that is not in GENERATORS; the message lists the known names."""


def generator_spec(name: str) -> tuple[str, str, dict[str, Any]]:
    """The registry entry of `name`, or UnknownGeneratorError listing the known names."""
    try:
        return GENERATORS[name]
    except KeyError:
        raise UnknownGeneratorError(
            f"unknown dataset generator {name!r}; known: {', '.join(sorted(GENERATORS))}"
        ) from None


def load_generator(name: str):
    """(function, registry kwargs, module) of `name`; imports the generator module now."""
    module_name, function_name, kwargs = generator_spec(name)
    module = importlib.import_module(module_name)
    return getattr(module, function_name), dict(kwargs), module


def package_version() -> str:
    """The installed dcsl_jax version, else the source tree's `__version__`."""
    try:
        from importlib.metadata import version
        return version("dcsl_jax")
    except Exception:
        import sys
        return str(getattr(sys.modules.get("dcsl_jax"), "__version__", "unknown"))


def generic_metadata(name: str, module, seed: int, episodes: int | None,
                     kwargs: dict[str, Any]) -> dict[str, Any]:
    """What every generated file records besides the generator's own statistics."""
    return {
        "generator": name,
        "generator_module": module.__name__,
        "generator_version": getattr(module, "VERSION", None),
        "dcsl_jax_version": package_version(),
        "seed": seed,
        "parameters": {"episodes": episodes, **kwargs},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def normalize_backend(name: str, backend: str | None) -> str | None:
    """None for every generator's default simulator (plain MuJoCo on the CPU, the
    reference: ``None`` or ``"mujoco"``), else ``"mjx"`` (batched MJX, the GPU path).

    Only generators whose function takes a ``backend`` argument (antmaze) accept ``"mjx"``;
    others raise ValueError before any work. The MJX generator uses the same draws and
    controller in float32 physics, so its file is a different dataset: it is cached under
    its own name (:func:`dataset_filename`).
    """
    if backend is None or backend == "mujoco":
        return None
    if backend not in BACKENDS:
        raise ValueError(f"generator backend must be one of {BACKENDS}, got {backend!r}")
    function, _, _ = load_generator(name)
    if "backend" not in inspect.signature(function).parameters:
        mjx_ones = sorted(n for n in GENERATORS if n.startswith("antmaze"))
        raise ValueError(f"generator {name!r} has no {backend!r} backend (plain MuJoCo only); "
                         f"batched MJX generation exists for: {', '.join(mjx_ones)}")
    return backend


def generate(name: str, path: str | os.PathLike, *, episodes: int | None = None,
             seed: int = 0, progress: bool = True, backend: str | None = None) -> Path:
    """Run generator `name` and write its dataset to `path` (D4RL layout, atomic).

    The metadata JSON next to the file holds the generic fields (generator, version,
    seed, parameters incl. a non-default ``backend``, created) and the generator's own
    (success statistics, sizes); the generator's values win on a clash of keys except for
    the generic ones.
    """
    from dcsl_jax.data.d4rl import write_d4rl
    backend = normalize_backend(name, backend)  # idempotent: ensure_dataset's value passes
    function, kwargs, module = load_generator(name)
    if backend is not None:
        kwargs["backend"] = backend
    arrays, own = function(episodes=episodes, seed=seed, progress=progress, **kwargs)
    metadata = {**own, **generic_metadata(name, module, seed, episodes, kwargs)}
    return write_d4rl(path, arrays, metadata)


def default_data_dir() -> Path:
    """$DCSL_DATA if set, else ~/.cache/dcsl_jax/data."""
    env = os.environ.get("DCSL_DATA")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "dcsl_jax" / "data"


def dataset_filename(name: str, episodes: int | None, seed: int,
                     backend: str | None = None) -> str:
    """`<name>[-n<episodes>][-<backend>]-s<seed>.hdf5`: one cached file per (generator,
    size, simulator, seed); the default simulator (plain MuJoCo) adds nothing."""
    size = "" if episodes is None else f"-n{episodes}"
    sim = "" if backend in (None, "mujoco") else f"-{backend}"
    return f"{name}{size}{sim}-s{seed}.hdf5"


def ensure_dataset(name: str, data_dir: str | os.PathLike | None = None, *,
                   episodes: int | None = None, seed: int = 0, progress: bool = True,
                   backend: str | None = None) -> Path:
    """The cached dataset of generator `name`, generated first if it is not there.

    The cache key is the file name alone (generator, episode count, seed); a file is
    trusted once present because it only ever appears through an atomic rename. Change
    a generator's procedure -> bump its VERSION and delete the cache (the version is
    recorded in the metadata, not in the name, so that users' paths stay stable).
    """
    generator_spec(name)                       # unknown names fail before any work
    backend = normalize_backend(name, backend)  # so do backends the generator lacks
    folder = Path(data_dir).expanduser() if data_dir is not None else default_data_dir()
    path = folder / dataset_filename(name, episodes, seed, backend)
    if path.exists():
        return path
    return generate(name, path, episodes=episodes, seed=seed, progress=progress, backend=backend)


__all__ = ["BACKENDS", "GENERATORS", "UnknownGeneratorError", "default_data_dir",
           "dataset_filename", "ensure_dataset", "generate", "generator_spec",
           "load_generator", "normalize_backend"]
