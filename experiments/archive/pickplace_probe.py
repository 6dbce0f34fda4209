"""Two probes of DCSL-SAC on pick-place, on our generated data.

`execution`: how skills execute. A policy (the prior-drawn reference, or seed k's greedy
policy of a downstream run) acts on N episodes from a key; for every executed skill it
records why the skill ended, its duration, the distance to its predicted target on the
termination dims at its end, at its first step and the least along it. Is the target
reachable at all: which fraction of skills ever comes within the threshold, and how far
they stand at the cap. Also the prior's return per executed skill (what sizes a reward
scale) on those episodes.

`policy`: how far pi has moved over a downstream run, from its kept checkpoints (and the
prior, pi at step 0). On a fixed set of high-level states (where skills started in
prior-drawn episodes from a key), per seed: KL(pi || p) as SAC reduces it, the distance
of pi's greedy skill from the prior's, and pi's use of the goal dims -- the change of
its greedy skill when only the goal is swapped for another state's, and the norm of
its first-layer goal weights (zero at initialisation) against the state weights'.

    python experiments/archive/pickplace_probe.py execution --skills RUN --out probe.json \
        [--set max_skill_steps=10] [--run DOWNSTREAM_RUN --seed 0]
    python experiments/archive/pickplace_probe.py policy --skills RUN --run DOWNSTREAM_RUN \
        --out policy.json
"""
from __future__ import annotations

import argparse
import json
import sys
import types
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
NEAR = (0.02, 0.05, 0.1, 0.2)


def _dcfg(task: str, run, sets: dict):
    """A downstream run's DownstreamConfig, or the task's with `sets` (plain MuJoCo)."""
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.config import downstream_config
    if run is not None:
        if sets:
            raise ValueError("--set applies without --run (a run has its own settings)")
        return DownstreamConfig.from_json((Path(run) / "config.json").read_text())
    return downstream_config(task, {"backend": "mujoco", **sets})


def _checkpoint(run: Path, step=None):
    from dcsl_jax import checkpoint as ckpt
    return ckpt.load_tree(Path(run) / "checkpoints", step)


def _seed_policy(tree, k):
    """A stand-in for seed k's SACState with what the policy reads."""
    import jax
    import jax.numpy as jnp
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[k],
                                    tree["agent"]["policy_params"])
    return types.SimpleNamespace(policy_params=params)


def record_skills(dcfg, skills, policy, episodes: int, key: int):
    """Roll `policy` out on `episodes` episodes (resets and steps from PRNGKey(key)) ->
    per executed skill: reason, duration, distance at its end / first step / least, and
    the high-level observations where skills started; with the rollout's return per skill."""
    import jax
    import numpy as np
    from dcsl_jax.agents import skill_env as se
    from dcsl_jax.agents.train import dcfg_envs, executed_skills
    skills = executed_skills(dcfg, skills)
    envs = dcfg_envs(dcfg)
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(key))
    state = envs.reset(jax.random.split(k_reset, episodes))
    carry = se.initial_carry(skills, episodes, (), state.info, dcfg.goal_dims)
    choose = jax.jit(lambda c, o, k: se.choose(skills, policy, c, o, k))
    advance = jax.jit(lambda c, r: se.advance(skills, dcfg.max_skill_steps, c, **r))
    dist = jax.jit(lambda target, obs: skills.distance(target, skills.observe(obs)))
    least = np.full(episodes, np.inf)
    first = np.zeros(episodes)
    rows, starts = [], []
    for k in jax.random.split(k_run, dcfg.steps_per_episode):
        carry, action = choose(carry, state.obs, k)
        new = np.asarray(carry.need) & np.asarray(carry.alive)
        starts.extend(np.asarray(carry.s0)[new])
        state = envs.step(state, np.asarray(action))
        results = {n: np.asarray(v) for n, v in se.step_results(state).items()}
        d = np.asarray(dist(carry.target, results["env_obs"]))
        first = np.where(new, d, first)
        least = np.where(new, d, np.minimum(least, d))
        carry, out = advance(carry, results)
        ended = np.asarray(out.valid)
        for e in np.flatnonzero(ended):
            rows.append((int(out.reason[e]), int(out.transition.duration[e]), float(d[e]),
                         float(first[e]), float(least[e]), float(out.transition.reward[e])))
    envs.close()
    stats = se.episode_stats(carry, dcfg.steps_per_episode)
    return np.asarray(rows), np.asarray(starts), {k: float(np.mean(v)) for k, v in stats.items()}


def summarize_skills(rows, threshold: float, cap: int) -> dict:
    import numpy as np
    from dcsl_jax.agents.skill_env import END_REASONS
    reason, duration, end, first, least, reward = rows.T
    at_cap = reason == END_REASONS.index("cap")
    q = lambda x: {f"p{int(100 * p)}": float(np.quantile(x, p)) for p in QUANTILES} \
        if len(x) else {}
    return {"skills": int(len(rows)), "threshold": threshold, "cap": cap,
            "ended": {n: float(np.mean(reason == i)) for i, n in enumerate(END_REASONS)},
            "duration_mean": float(duration.mean()),
            "reward_per_skill": float(reward.mean()),
            "distance_at_cap": q(end[at_cap]),
            "distance_at_first_step": q(first),
            "least_distance": q(least),
            "ever_within": {str(t): float(np.mean(least < t)) for t in NEAR},
            "at_cap_ever_within": {str(t): float(np.mean(least[at_cap] < t)) for t in NEAR}}


def policy_probe(dcfg, skills, run: Path, states, steps) -> dict:
    """pi against the prior on `states` [N, D + G] at each kept checkpoint of `run`."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from dcsl_jax.agents import sac
    from dcsl_jax.agents.sac_agent import make_sac_agent, network_input
    from dcsl_jax.agents.train import executed_skills
    skills = executed_skills(dcfg, skills)
    agent = make_sac_agent(dcfg, skills)
    c = skills.cfg
    scfg = dataclasses.replace(dcfg.sac, policy_hidden=c.model.hidden, policy_layers=c.model.mlp_layers,
                               log_std_min=c.model.log_std_min, log_std_max=c.model.log_std_max)
    x = network_input(skills, jnp.asarray(states))
    d = skills.obs_dim
    swapped = x.at[:, d:].set(jnp.roll(x[:, d:], 1, axis=0))   # another state's goal
    p_mean, p_log_std = skills.model_prior(x[:, :d])

    def one(params):
        mean, log_std = sac.policy_dist(scfg, params, x)
        kl = sac.prior_divergence(scfg, mean, log_std, p_mean, p_log_std)
        other = sac.deterministic_skill(scfg, params, swapped)
        kernel = params["mlp"]["dense_0"]["kernel"]
        return {"kl": float(jnp.mean(kl)),
                "skill_moved": float(jnp.mean(jnp.abs(jnp.tanh(mean) - jnp.tanh(p_mean)))),
                "goal_swap_change": float(jnp.mean(jnp.abs(jnp.tanh(mean) - other))),
                "goal_weight_ratio": float(jnp.linalg.norm(kernel[d:]) /
                                           jnp.linalg.norm(kernel[:d]))}

    init = agent.init(jax.random.PRNGKey(0)).policy_params
    out = {"0": [one(init)] * dcfg.seeds}
    for step in steps:
        tree = _checkpoint(run, step)
        out[str(step)] = [one(_seed_policy(tree, k).policy_params) for k in range(dcfg.seeds)]
    return out


def main(argv=None) -> int:
    import numpy as np
    from dcsl_jax.overrides import parse_override
    from dcsl_jax.agents.sac_agent import make_sac_agent
    from dcsl_jax.agents.train import prior_policy, executed_skills
    from dcsl_jax.extraction.skillset import SkillSet

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("probe", choices=("execution", "policy"))
    p.add_argument("--task", default="pickplace-rp")
    p.add_argument("--skills", type=Path, required=True, help="extraction run directory")
    p.add_argument("--run", type=Path, default=None, help="a downstream run directory")
    p.add_argument("--seed", type=int, default=0, help="which seed's policy of --run")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--key", type=int, default=1, help="episodes' key (evaluation: 2025)")
    p.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    skills = SkillSet.load(args.skills)
    dcfg = _dcfg(args.task, args.run, dict(args.set))
    result = {"task": args.task, "skills": str(args.skills), "run": str(args.run),
              "episodes": args.episodes, "key": args.key, "data": "generated (ours)",
              "settings": dict(args.set)}
    if args.probe == "execution":
        if args.run is None:
            policy, who = prior_policy(executed_skills(dcfg, skills)), "prior-drawn"
        else:
            agent = make_sac_agent(dcfg, executed_skills(dcfg, skills))
            policy = agent.policy(_seed_policy(_checkpoint(args.run), args.seed), False)
            who = f"seed {args.seed}'s greedy policy"
        rows, _, stats = record_skills(dcfg, skills, policy, args.episodes, args.key)
        rule = executed_skills(dcfg, skills).rule
        cap = dcfg.max_skill_steps or int(rule.max_skill_steps)
        result.update(policy=who, episode_stats=stats,
                      skills_executed=summarize_skills(rows, float(rule.threshold), cap))
    else:
        _, states, _ = record_skills(dcfg, skills, prior_policy(skills), args.episodes,
                                     args.key)
        kept = sorted(int(c.name) for c in (args.run / "checkpoints").iterdir()
                      if c.name.isdigit())
        result.update(states=int(len(states)), by_episode=policy_probe(
            dcfg, skills, args.run, np.asarray(states), kept))
    from dcsl_jax.extraction.provenance import recorded_dataset, skills_record
    from dcsl_jax.provenance import provenance, skills_fingerprint
    result["provenance"] = provenance({"downstream": json.loads(dcfg.to_json())},
                                      dataset=recorded_dataset(args.skills),
                                      skills=skills_fingerprint(skills_record(skills)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1)[:3000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
