"""Env steps/s for every registered env: MJX batched (jit(vmap) in a lax.scan), plain
MuJoCo single process, and a Gymnasium AsyncVectorEnv over all CPU cores; compile time.

Usage (GPU, the lead):   source tools/gpu/gpu_env.sh && python bench/env_speed.py
CPU smoke run:           python bench/env_speed.py --quick
AntMaze wall designs:    --antmaze-variants "none;quadrant,all;quadrant,torso_ankles;full,all;quadrant,all,100,50"
  (walls,wall_colliders[,solver_iterations,ls_iterations[,max_contacts]]; empty = the MJX
  defaults of dcsl_jax.envs.antmaze: MJX_SOLVER, MJX_MAX_CONTACTS; "quadrant,all,100,50,0" =
  D4RL's solver settings and every contact slot, the design before the MJX caps); "none" is
  the open-floor ant, the wall-free reference of the speed goal (docs/envs_antmaze.md).
Compile time is split into trace+lower and XLA compile (``jit(f).lower(...).compile()``).
Envs whose module is missing are skipped (reported). Prints a table; writes JSON to
$OUT/env_speed[_<tag>].json if $OUT is set, else bench/results/.
Random actions in [-1, 1]; episodes never reset (steady-state physics cost).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import time
from pathlib import Path

import numpy as np


def _mjx_rate(env, batch: int, steps: int, seed: int = 0, torso_z: bool = False):
    """Steps/s of ``steps`` random-action steps of ``batch`` vmapped envs (second call of
    the compiled rollout). ``torso_z``: also report the ant torso's height range (qpos[2];
    AntMaze only -- other models' qpos[2] is not a height)."""
    import jax

    reset = jax.jit(jax.vmap(env.reset))
    lo, hi = env.action_bounds

    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
            return jax.vmap(env.step)(s, a), None
        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    state = jax.block_until_ready(reset(keys))
    t0 = time.time()
    lowered = jax.jit(rollout).lower(state, jax.random.PRNGKey(1))
    t1 = time.time()
    compiled = lowered.compile()
    t2 = time.time()
    state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))  # first run: load
    t3 = time.time()
    state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2)))
    dt = time.time() - t3
    obs = np.asarray(state.obs)
    out = {"steps_per_s": batch * steps / dt, "compile_s": t2 - t0, "lower_s": t1 - t0,
           "xla_compile_s": t2 - t1, "first_run_s": t3 - t2,
           "finite": bool(np.isfinite(obs).all())}
    if torso_z:
        z = np.asarray(state.data.qpos)[:, 2]
        out.update(torso_z_min=float(z.min()), torso_z_max=float(z.max()))
    return out


def _cpu_rate(make, steps: int):
    import jax

    env = make()
    s = env.reset(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    lo, hi = env.action_bounds
    acts = rng.uniform(lo, hi, (steps, env.action_size)).astype(np.float32)
    t0 = time.time()
    for a in acts:
        s = env.step(s, a)
    return {"steps_per_s": steps / (time.time() - t0)}


class _MakeGym:
    """Picklable env_fn for AsyncVectorEnv workers."""

    def __init__(self, name, kwargs):
        self.name, self.kwargs = name, kwargs

    def __call__(self):
        from dcsl_jax.envs import make_env
        from dcsl_jax.envs.gym import GymnasiumEnv
        return GymnasiumEnv(lambda: make_env(self.name, backend="mujoco", **self.kwargs))


def _vector_rate(name, kwargs, steps: int, n: int):
    import gymnasium

    venv = gymnasium.vector.AsyncVectorEnv([_MakeGym(name, kwargs) for _ in range(n)],
                                           context="spawn")
    venv.reset(seed=0)
    for _ in range(3):
        venv.step(venv.action_space.sample())
    t0 = time.time()
    for _ in range(steps):
        venv.step(venv.action_space.sample())
    dt = time.time() - t0
    venv.close()
    return {"steps_per_s": n * steps / dt, "workers": n}


def _variants(spec: str):
    out = []
    for item in filter(None, spec.split(";")):
        p = item.split(",")
        kw = {"walls": p[0], "wall_colliders": p[1] if len(p) > 1 else "all"}
        for key, v in zip(("solver_iterations", "ls_iterations", "max_contacts"), p[2:]):
            if v:
                kw[key] = int(v)
        out.append((item, kw))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: tiny batches/steps")
    ap.add_argument("--envs", default="antmaze-medium,antmaze-large,pointmaze-medium,"
                    "pointmaze-large,pickplace,peginsert")
    ap.add_argument("--batches", default=None, help="comma list (default 1,128,1024,4096)")
    ap.add_argument("--steps", type=int, default=None, help="scan length per timed rollout")
    ap.add_argument("--antmaze-variants", default="none;halfspace,all;quadrant,all,,,0;"
                    "quadrant,all,100,50,0;none,all,,,0",
                    help="';'-separated; the default design (quadrant,all, capped) is the "
                         "mjx_<batch> rows")
    ap.add_argument("--variant-batch", type=int, default=4096)
    ap.add_argument("--no-vector", action="store_true")
    ap.add_argument("--cpu-only", action="store_true",
                    help="only the plain-MuJoCo and vector-env baselines (no MJX rows)")
    ap.add_argument("--tag", default="", help="JSON file name suffix: env_speed_<tag>.json")
    ap.add_argument("--stock-rk4", action="store_true",
                    help="skip the rolled-RK4 patch (envs/mjx_fixes.py): compare compile times")
    ap.add_argument("--budget-s", type=float, default=330.0,
                    help="skip remaining MJX measurements once this much time has passed")
    args = ap.parse_args()
    import jax
    from dcsl_jax.envs import make_env
    from dcsl_jax.tasks import ENVS
    if args.stock_rk4:
        from dcsl_jax.envs.backends import MjxBackend
        MjxBackend.rolled_rk4 = False  # this bench process only: MJX's own RK4 unrolling

    batches = [int(b) for b in (args.batches or ("1,8" if args.quick else "1,128,1024,4096")).split(",")]
    steps = args.steps or (5 if args.quick else 100)
    cpu_steps = 50 if args.quick else 1000
    ncpu = os.cpu_count() or 1
    t_start = time.time()
    rows, results = [], {"device": str(jax.devices()[0]), "jax": jax.__version__,
                         "cpu_count": ncpu, "rk4": "stock" if args.stock_rk4 else "rolled",
                         "envs": {}}
    out = Path(os.environ["OUT"]) if os.environ.get("OUT") else Path(__file__).parent / "results"
    out.mkdir(parents=True, exist_ok=True)

    suffix = "".join(f"_{t}" for t in (args.tag, "stockrk4" if args.stock_rk4 else "") if t)
    path = out / f"env_speed{suffix}.json"

    def save():  # after every measurement: a run cut off by a time limit keeps its rows
        path.write_text(json.dumps(results, indent=2))
    for name in args.envs.split(","):
        module = ENVS[name].module
        try:
            importlib.import_module(module)
        except ImportError as e:
            results["envs"][name] = {"skipped": f"{module}: {e}"}
            print(f"skip {name}: {e}")
            continue
        r = results["envs"][name] = {}
        env = None if args.cpu_only else make_env(name, backend="mjx")
        for b in ([] if args.cpu_only else batches):
            if time.time() - t_start > args.budget_s:
                r[f"mjx_{b}"] = {"skipped": "time budget"}; continue
            r[f"mjx_{b}"] = _mjx_rate(env, b, steps, torso_z=name.startswith("antmaze"))
            rows.append((name, f"mjx x{b}", r[f"mjx_{b}"]["steps_per_s"], r[f"mjx_{b}"]["compile_s"]))
            print(rows[-1], flush=True); save()
        r["mujoco_1proc"] = _cpu_rate(lambda: make_env(name, backend="mujoco"), cpu_steps)
        rows.append((name, "mujoco 1 proc", r["mujoco_1proc"]["steps_per_s"], 0.0))
        if not args.no_vector:
            n = 2 if args.quick else ncpu
            r["gym_vector"] = _vector_rate(name, {}, 20 if args.quick else 300, n)
            rows.append((name, f"gym vector x{n}", r["gym_vector"]["steps_per_s"], 0.0))
        best = max((v["steps_per_s"] for k, v in r.items() if k.startswith("mjx_") and "steps_per_s" in v), default=None)
        if best and "gym_vector" in r:
            r["mjx_best_over_vector"] = best / r["gym_vector"]["steps_per_s"]
        if name == "antmaze-large" and not args.cpu_only:
            vb = 8 if args.quick else args.variant_batch
            for label, kw in _variants(args.antmaze_variants):
                if time.time() - t_start > args.budget_s:
                    r[f"variant[{label}]"] = {"skipped": "time budget"}; continue
                venv = make_env(name, backend="mjx", **kw)
                r[f"variant[{label}]"] = _mjx_rate(venv, vb, steps, torso_z=True)
                rows.append((name, f"mjx x{vb} [{label}]", r[f"variant[{label}]"]["steps_per_s"],
                             r[f"variant[{label}]"]["compile_s"]))
                print(rows[-1], flush=True); save()
    print(f"\n{'env':18s} {'mode':34s} {'steps/s':>12s} {'compile s':>10s}")
    for n, mode, sps, c in rows:
        print(f"{n:18s} {mode:34s} {sps:12.0f} {c:10.1f}")
    save()
    print("wrote", path, f"({time.time() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
