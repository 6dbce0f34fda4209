"""A paper row's downstream program by phase: compile, env steps, policy + decoder inference,
SAC updates, evaluation, and the whole chunk, at the row's batch (methods x seeds x envs).

    python bench/row_profile.py --task pickplace-rp --seeds 5 --envs 256      # GPU
    python bench/row_profile.py --quick                                        # CPU-sized

The row is agents/population.py's: every method's skills (randomly initialised at the
task preset's architecture with the method's execution rule: speed does not depend on
what they learned) x seeds, one `jit(vmap(chunk))`. Each phase runs as its own jitted
program over the same members:
  raw_env      the envs alone, random actions, as many low-level steps as one chunk
  collect      streaming collection of one chunk (env + pi + decoder + target), no update
  updates      the SAC updates of one chunk (`updates_per_episode` per completed episode)
  evaluate     one evaluation on the fixed episodes
  chunk        the population's real chunk (all of the above), after its compile
inference = collect - raw_env; the loop's cost = chunk / raw_env at the same env steps.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from common import write_results


def random_skills(task: str, method: str):
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.model import init_params
    from dcsl_jax.extraction.skillset import SkillSet
    cfg = get_config(task, method=method)
    return SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)


def wall(fn, *args, repeats: int = 2):
    """(first call s incl. compile, best of `repeats` further calls s, output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def profile(task: str, methods: list, seeds: int, num_envs: int, eval_every: int,
            repeats: int, overrides: dict) -> list[dict]:
    from dcsl_jax.agents import stream
    from dcsl_jax.agents.config import AGENTS, DownstreamConfig
    from dcsl_jax.agents.population import make_population
    from dcsl_jax.agents.train import dcfg_envs, make_evaluate, make_member
    dcfg = DownstreamConfig.for_task(task, seeds=seeds, num_envs=num_envs,
                                     eval_every=eval_every, collect="stream", **overrides)
    envs = dcfg_envs(dcfg)
    pop = make_population({m: random_skills(task, m) for m in methods}, 0, seeds)
    init, chunk, _ = make_member(dcfg, envs)
    members = len(methods) * seeds
    state = jax.jit(jax.vmap(init))(pop.keys, pop.skills)
    n = jnp.int32(eval_every)
    chunk_all = jax.jit(jax.vmap(chunk, in_axes=(0, None, 0)))
    t0 = time.perf_counter()
    compiled = chunk_all.lower(state, n, pop.skills).compile()
    compile_s = time.perf_counter() - t0
    # chunks until every member's buffer holds a batch (its updates have started)
    while int(np.min(np.asarray(state.updates))) == 0:
        state, _ = jax.block_until_ready(compiled(state, n, pop.skills))
    first, best, (after, _) = wall(compiled, state, n, pop.skills, repeats=repeats)
    chunk_s = min(first, best)                          # a compiled call: no compile inside
    # what one chunk did, per member (means)
    episodes = float(np.mean(np.asarray(after.episodes - state.episodes)))
    updates = int(np.mean(np.asarray(after.updates - state.updates)))
    steps = int(np.asarray(after.collection.clock - state.collection.clock).max())
    agent_of = lambda skills: AGENTS[dcfg.agent](dcfg, skills)

    def collect_only(s, skills):
        agent = agent_of(skills)
        offsets = stream.start_offsets(num_envs, dcfg.steps_per_episode, dcfg.stream_steps,
                                       dcfg.stream_stagger)

        def body(col, k):
            col, out, _, _ = stream.collect(
                envs, skills, agent.policy(s.agent, True), agent.policy_state(num_envs),
                dcfg.goal_dims, dcfg.max_skill_steps, dcfg.stream_steps, 10 ** 9,
                dcfg.steps_per_episode, offsets, col, k)
            return col, jnp.sum(out.valid)
        return jax.lax.scan(body, s.collection,
                            jax.random.split(s.rng, steps // dcfg.stream_steps))[1]

    def raw_env(s, skills):
        def body(env_state, k):
            a = jax.random.uniform(k, (num_envs, envs.env.action_size), minval=-1, maxval=1)
            return envs.step(env_state, a), ()
        return jax.lax.scan(body, s.collection.env_state, jax.random.split(s.rng, steps))[0].obs

    def updates_only(s, skills):
        agent = agent_of(skills)
        body = lambda a, k: (agent.update(a, s.buffer, k)[0], ())
        return jax.lax.scan(body, s.agent, jax.random.split(s.rng, updates))[0]

    def evaluate_only(s, skills):
        agent = agent_of(skills)
        return make_evaluate(dcfg, skills, envs, lambda a: agent.policy(a, False))(
            s.agent, agent.policy_state(dcfg.num_eval))

    rows = [{"phase": "compile", "s": compile_s}]
    for name, fn in (("raw_env", raw_env), ("collect", collect_only),
                     ("updates", updates_only), ("evaluate", evaluate_only)):
        first, best, _ = wall(jax.jit(jax.vmap(fn)), after, pop.skills, repeats=repeats)
        rows.append({"phase": name, "s": best, "compile_s": first - best})
    rows.append({"phase": "chunk", "s": chunk_s})
    by = {r["phase"]: r["s"] for r in rows}
    rows.append({"phase": "inference (collect - raw_env)", "s": by["collect"] - by["raw_env"]})
    env_steps = members * num_envs * steps
    for r in rows:
        if r["phase"] != "compile":
            r["share_of_chunk"] = r["s"] / chunk_s
    summary = {"task": task, "methods": methods, "seeds": seeds, "members": members,
               "envs_per_member": num_envs, "episodes_per_chunk": episodes,
               "updates_per_chunk": updates, "low_level_steps_per_chunk": steps,
               "raw_env_steps_per_s": env_steps / by["raw_env"],
               "loop_vs_raw_env_x": chunk_s / by["raw_env"],
               "paper_budget_s_est": compile_s + chunk_s * -(-dcfg.episodes // eval_every)}
    return rows, summary


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pickplace-rp")
    p.add_argument("--methods", default="dcsl,dcsl-norelabel,spirl,skimo")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--eval-every", type=int, default=400)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--quick", action="store_true",
                   help="pointmaze-medium, 2 methods x 2 seeds x 8 envs, 60-step episodes")
    args = p.parse_args()
    overrides = {}
    if args.quick:
        args.task, args.methods, args.seeds, args.envs, args.eval_every = \
            "pointmaze-medium", "dcsl,spirl", 2, 8, 8
        overrides = dict(episode_length=60, eval_episodes=8, buffer_capacity=4096)
    rows, summary = profile(args.task, args.methods.split(","), args.seeds, args.envs,
                            args.eval_every, args.repeats, overrides)
    print(summary)
    write_results(f"row_profile_{args.task}", rows, summary)


if __name__ == "__main__":
    main()
