"""Scripted-policy success in our batched MJX Meta-World envs vs metaworld's CPU env.

For each task (pick-place-v3, peg-insert-side-v3): the seeded MT1 tasks (50 per seed;
``--tasks`` > 50 adds MT1 seeds 1, 2, ...) are reset together in one ``vmap``ed MJX env,
the scripted policy (a pure jnp port of metaworld's, ``dcsl_jax.data.generate.metaworld.
scripted_policy``) acts for 200 steps inside one jitted ``lax.scan``, and an episode counts
as a success if any step succeeds. The same tasks run in metaworld's own CPU env with its
numpy policy. Also records compile time, batched env steps/s, and (``--sweep``) the
throughput with other solver settings.

Box-box contacts use MuJoCo C's algorithm in MJX (``MetaWorld(box_box="c")``, the default;
docs/envs_metaworld.md, "peg-insert in MJX"); ``--box-box mjx`` runs MJX 3.3.0's own collider
instead (the pre-fix baseline; the choice is process-wide, so it is one per run).

Prints a table and writes JSON to ``$OUT/metaworld_policy_success.json`` (or ``--out``).
GPU (lead):  source tools/gpu/gpu_env.sh && python bench/metaworld_policy_success.py
Solver sweep (one env per call):  ... --envs pick-place-v3 --sweep --skip-cpu
Other solver settings:            ... --variants "solver_iterations=50,ls_iterations=50"
Throughput at a larger batch:     ... --tasks 1024 --skip-cpu   (MT1 seeds 0..20)
CPU smoke:   python bench/metaworld_policy_success.py --tasks 2 --steps 5
"""

from __future__ import annotations

import argparse
import contextlib
import threading
import json
import os
import time
import warnings

import numpy as np


def mt1_tasks(task: str, n: int) -> np.ndarray:
    from dcsl_jax.envs.metaworld_model import mt1_rand_vecs

    vecs, seed = [], 0
    while sum(len(v) for v in vecs) < n:
        vecs.append(mt1_rand_vecs(task, seed))
        seed += 1
    return np.concatenate(vecs)[:n]


def run_mjx(task: str, rand_vecs: np.ndarray, steps: int, run_lock=None, **env_kwargs) -> dict:
    """Build + compile (may overlap with other threads), then run alone under
    ``run_lock`` so that the timed GPU run shares the device with nobody."""
    import jax
    import jax.numpy as jnp

    from dcsl_jax.data.generate.metaworld import scripted_policy
    from dcsl_jax.envs.metaworld import MetaWorld

    t0 = time.perf_counter()
    env = MetaWorld(task, backend="mjx", rand_vecs=rand_vecs, **env_kwargs)
    build_s = time.perf_counter() - t0
    policy = scripted_policy(task)

    def episode(rv):
        s = jax.vmap(env.reset_to_task)(rv)

        def body(s, _):
            a = jax.vmap(policy)(s.obs)
            s = jax.vmap(env.step)(s, a)
            return s, (s.info["success"], s.reward)

        s, (succ, rew) = jax.lax.scan(body, s, None, length=steps)
        return succ.max(0), rew.sum(0), jnp.isfinite(s.obs).all()

    fn = jax.jit(episode)
    rv = jnp.asarray(rand_vecs, jnp.float32)
    t0 = time.perf_counter()
    compiled = fn.lower(rv).compile()
    compile_s = time.perf_counter() - t0
    with run_lock or contextlib.nullcontext():
        t0 = time.perf_counter()
        succ, ret, finite = jax.block_until_ready(compiled(rv))
        run_s = time.perf_counter() - t0
    n = len(rand_vecs)
    return {"success_rate": float(np.mean(succ)), "per_task_success": np.asarray(succ).tolist(),
            "return_mean": float(np.mean(ret)), "all_finite": bool(finite),
            "build_s": round(build_s, 2), "compile_s": round(compile_s, 2),
            "run_s": round(run_s, 3), "batch": n, "steps": steps,
            "env_steps_per_s": round(n * steps / run_s, 1)}


def run_cpu(task: str, rand_vecs: np.ndarray, steps: int) -> dict:
    from dcsl_jax.data.generate.metaworld import make_task_env, set_task
    from metaworld import policies

    pol = {"pick-place-v3": policies.SawyerPickPlaceV3Policy,
           "peg-insert-side-v3": policies.SawyerPegInsertionSideV3Policy}[task]()
    env, wins, rets = make_task_env(task), [], []
    t0 = time.perf_counter()
    for rv in rand_vecs:
        set_task(env, task, rv)
        o, _ = env.reset()
        won, ret = 0.0, 0.0
        for _ in range(steps):
            a = pol.get_action(o)
            o, r, _, _, info = env.step(a)
            won, ret = max(won, info["success"]), ret + r
        wins.append(won)
        rets.append(ret)
    run_s = time.perf_counter() - t0
    return {"success_rate": float(np.mean(wins)), "per_task_success": wins,
            "return_mean": float(np.mean(rets)), "run_s": round(run_s, 2),
            "env_steps_per_s": round(len(rand_vecs) * steps / run_s, 1)}


SWEEP = "tolerance=1e-6;ls_iterations=4;solver_iterations=4,ls_iterations=4"


def _kwargs(item: str) -> dict:
    """'solver_iterations=8,ls_iterations=20' -> {"solver_iterations": 8, ...}"""
    out = {}
    for part in item.split(","):
        key, value = part.split("=")
        out[key.strip()] = float(value) if key.strip() == "tolerance" else int(value)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", type=int, default=50, help="seeded MT1 tasks per env (>= 50 on GPU)")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--envs", default="pick-place-v3,peg-insert-side-v3")
    p.add_argument("--skip-cpu", action="store_true", help="skip metaworld's CPU reference")
    p.add_argument("--sweep", action="store_true",
                   help="also run solver variants (tolerance=1e-6; ls_iterations=4; iterations=4 + "
                        "ls_iterations=4): 3 extra compiles per env, run it per env")
    p.add_argument("--variants", default="",
                   help="';'-separated MetaWorld solver kwargs, each run as an extra MJX "
                        "compile, e.g. 'solver_iterations=8,ls_iterations=20;tolerance=1e-6'")
    p.add_argument("--serial", action="store_true", help="no overlapping of compiles/CPU runs")
    p.add_argument("--box-box", default="c", choices=("c", "mjx"),
                   help="MJX box-box collider: C's algorithm (default) or MJX's own")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import jax

    # metaworld's policies warn "Constant(s) may be too high" every step (thread-safe
    # global filter; catch_warnings is not thread-safe).
    warnings.filterwarnings("ignore", message=".*Constant.*")
    lock = threading.Lock()
    result = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind,
              "jax": jax.__version__, "tasks": args.tasks, "steps": args.steps,
              "box_box": args.box_box, "envs": {}}
    t_all = time.perf_counter()
    tasks = args.envs.split(",")
    spec = args.variants
    if args.sweep:
        spec = ";".join(filter(None, [spec, SWEEP]))
    variants = [(item, _kwargs(item)) for item in filter(None, spec.split(";"))]
    vecs = {task: mt1_tasks(task, args.tasks) for task in tasks}
    # Compiles (XLA, C++, GIL released) of both envs and the CPU references overlap in
    # threads: the GPU run of one scan is a single dispatch, so overlap barely touches it.
    from concurrent.futures import ThreadPoolExecutor

    jobs = {}
    with ThreadPoolExecutor(max_workers=1 if args.serial else 8) as pool:
        for task in tasks:
            jobs[(task, "mjx")] = pool.submit(run_mjx, task, vecs[task], args.steps, lock,
                                              box_box=args.box_box)
            if not args.skip_cpu:
                jobs[(task, "metaworld_cpu")] = pool.submit(run_cpu, task, vecs[task], args.steps)
            for name, kw in variants:
                jobs[(task, f"mjx[{name}]")] = pool.submit(run_mjx, task, vecs[task],
                                                           args.steps, lock,
                                                           box_box=args.box_box, **kw)
        for (task, key), fut in jobs.items():
            result["envs"].setdefault(task, {})[key] = fut.result()
    for task, entry in result["envs"].items():
        if "metaworld_cpu" in entry:
            entry["success_gap_points"] = round(
                100 * (entry["mjx"]["success_rate"] - entry["metaworld_cpu"]["success_rate"]), 1)
        print(task, json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "per_task_success"}
                                if isinstance(v, dict) else v for k, v in entry.items()}), flush=True)
    result["total_s"] = round(time.perf_counter() - t_all, 1)

    print(f"\n{'env':22s} {'MJX success':>12s} {'CPU success':>12s} {'gap pts':>8s} "
          f"{'compile s':>10s} {'MJX steps/s':>12s}")
    for task, e in result["envs"].items():
        cpu = e.get("metaworld_cpu", {}).get("success_rate", float("nan"))
        print(f"{task:22s} {e['mjx']['success_rate']:12.3f} {cpu:12.3f} "
              f"{e.get('success_gap_points', float('nan')):8.1f} {e['mjx']['compile_s']:10.1f} "
              f"{e['mjx']['env_steps_per_s']:12.1f}")
    out = args.out or (os.path.join(os.environ["OUT"], "metaworld_policy_success.json")
                       if os.environ.get("OUT") else None)
    if out:
        with open(out, "w") as f:
            json.dump(result, f, indent=1)
        print("wrote", out)
    return result


if __name__ == "__main__":
    main()
