"""CEM agent decision speed: one policy call for E envs of which a fraction needs a new
skill, planned (a) only for the needing envs, gathered `chunk` at a time (the default),
(b) for all E envs (`plan_all`); and the cost per planned decision.

    python bench/cem_speed.py --task antmaze-large --envs 1024 --need 0.1
    python bench/cem_speed.py --quick            # pointmaze-medium, 16 envs (CPU-sized)

SkiMo's planner settings (CEMConfig defaults: 512 + 25 sequences x 6 iterations, horizon
K = 10, at the full horizon) and skill-model heads (SkillModelConfig defaults); skills
randomly initialised at the task preset's architecture (speed does not depend on them).
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

from common import timed, write_results


def decision_rows(task: str, num_envs: int, need_frac: float, chunk: int | None) -> list:
    from dcsl_jax.agents import cem_agent
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.model import init_params
    from dcsl_jax.extraction.skillset import SkillSet
    cfg = get_config(task)
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
    base = DownstreamConfig(task=task, agent="cem")
    agent = cem_agent.make_cem_agent(base, skills)
    state = agent.init(jax.random.PRNGKey(0))
    # past warm-up, at the full horizon and the final std floor
    state = state.replace(episodes=jnp.int32(10**6), env_steps=jnp.int32(10**8))
    obs = jax.random.normal(jax.random.PRNGKey(1), (num_envs, skills.obs_dim))
    n_need = max(1, round(need_frac * num_envs))
    need = jnp.arange(num_envs) < n_need
    need = jax.random.permutation(jax.random.PRNGKey(2), need)
    prev = agent.policy_state(num_envs)
    rows = []
    for plan_all in (False, True):
        ccfg = dataclasses.replace(base.cem, plan_all=plan_all, plan_chunk=chunk)
        make = cem_agent.make_policy(dataclasses.replace(base, cem=ccfg), skills)
        step = jax.jit(lambda s, o, n, r, p: make(s, True)(o, n, r, p))
        first, median, _ = timed(step, state, obs, need, jax.random.PRNGKey(3), prev, repeats=5)
        m = ccfg.plan_chunk or max(1, num_envs // 8)
        rows.append({"task": task, "envs": num_envs, "need": n_need,
                     "mode": "plan_all" if plan_all else f"needing (chunk {m})",
                     "planned": num_envs if plan_all else -(-n_need // m) * m,
                     "step_ms": 1e3 * median, "ms_per_decision": 1e3 * median / n_need,
                     "compile_s": first - median})
    return rows


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="antmaze-large")
    p.add_argument("--envs", default="1024")
    p.add_argument("--need", type=float, default=0.1,
                   help="fraction of envs whose skill just ended (~1 / mean skill length)")
    p.add_argument("--chunk", type=int, default=None, help="plan_chunk (None: E // 8)")
    p.add_argument("--quick", action="store_true", help="pointmaze-medium, 16 envs")
    args = p.parse_args()
    if args.quick:
        args.task, args.envs, args.need = "pointmaze-medium", "16", 0.125
    rows = []
    for e in (int(x) for x in args.envs.split(",")):
        rows += decision_rows(args.task, e, args.need, args.chunk)
    write_results(f"cem_speed_{args.task}", rows, {"need_fraction": args.need})


if __name__ == "__main__":
    main()
