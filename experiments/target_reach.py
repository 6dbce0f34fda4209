"""How close executed skills come to their predicted target states (writes
docs/bench_results/target_reach_<task>_cpu_<date>.json).

A skill ends early only where ||s_hat - s|| on the termination dims falls under the task's
threshold (SkillSet.reached; pick-place: hand xyz + gripper, 0.02). Here every skill drawn
from the prior p(z | s) runs its whole cap (30 steps) in plain MuJoCo from the states a
prior-driven episode visits, and the distance to its s_hat = O(T(E(s0), z)) is read at
every step: the fraction that ever come under the threshold (and under 2x, 5x it), the
closest approach and at which step, the distance at the cap. One reading per committed
skills archive (`--skills NAME=DIR`, an unpacked `*-skills.tgz`), on the same episodes.
"""
from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from dcsl_jax.agents.env_batch import make_task_env
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.provenance import provenance

FACTORS = (1, 2, 5)


def distances(skills: SkillSet, task: str, episodes: int, seed: int, episode_length: int):
    """[skills, cap, dims] |s_hat - s| on each termination dim after each step of every
    skill; the threshold; the dims."""
    env = make_task_env(task, backend="mujoco", episode_length=episode_length)
    cap = int(skills.rule.max_skill_steps)

    @jax.jit
    def start(obs, rng):
        view = skills.observe(obs)
        mean, log_std = skills.prior(view)
        z = jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape))
        return z, skills.target(view, z)

    act = jax.jit(lambda obs, z: skills.act(skills.observe(obs), z))
    dims = np.flatnonzero(np.asarray(skills.rule.termination_mask))
    gap = jax.jit(lambda s_hat, obs: jnp.abs(s_hat - skills.observe(obs))[dims])
    rows = []
    rng = jax.random.PRNGKey(seed)
    for _ in tqdm(range(episodes), desc="episodes", leave=False):
        rng, k_reset = jax.random.split(rng)
        state = env.reset(k_reset)
        t = 0
        while t + cap <= episode_length:
            rng, k_z = jax.random.split(rng)
            z, s_hat = start(state.obs, k_z)
            row = []
            for _ in range(cap):
                state = env.step(state, act(state.obs, z))
                row.append(np.asarray(gap(s_hat, state.obs)))
            rows.append(row)
            t += cap
    return np.asarray(rows), float(skills.rule.threshold), dims


def reading(gaps: np.ndarray, threshold: float, dims) -> dict:
    d = np.sqrt((gaps ** 2).sum(axis=-1))          # SkillSet.distance
    step = d.argmin(axis=1)
    rows = np.arange(len(d))
    closest, at_closest = d[rows, step], gaps[rows, step]
    out = {"skills": int(d.shape[0]), "threshold": threshold,
           "closest_median": float(np.median(closest)),
           "closest_p10_p90": [float(np.percentile(closest, 10)),
                               float(np.percentile(closest, 90))],
           "closest_step_median": float(np.median(step + 1)),
           "at_cap_median": float(np.median(d[:, -1])),
           "at_step_median": {str(k): float(np.median(d[:, k - 1])) for k in (5, 10, 20)},
           "per_dim_gap_at_closest_median": {str(int(i)): float(np.median(at_closest[:, j]))
                                             for j, i in enumerate(dims)}}
    for f in FACTORS:
        out[f"ever_under_{f}x"] = float((closest < f * threshold).mean())
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pickplace-rp")
    p.add_argument("--skills", action="append", required=True, metavar="NAME=DIR")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--episode-length", type=int, default=200)
    p.add_argument("--seed", type=int, default=2025)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    result, table = {}, ["| skills | skills read | ever < thr / 2x / 5x | closest (median, p10–p90) "
                         "| step of closest | at step 10 | at the cap |", "|---|---|---|---|---|---|---|"]
    for spec in a.skills:
        name, _, folder = spec.partition("=")
        r = result[name] = reading(*distances(SkillSet.load(Path(folder)), a.task,
                                              a.episodes, a.seed, a.episode_length))
        table.append(f"| {name} | {r['skills']} | {r['ever_under_1x']:.1%} / "
                     f"{r['ever_under_2x']:.1%} / {r['ever_under_5x']:.1%} | "
                     f"{r['closest_median']:.3f} ({r['closest_p10_p90'][0]:.3f}–"
                     f"{r['closest_p10_p90'][1]:.3f}) | {r['closest_step_median']:.0f} | "
                     f"{r['at_step_median']['10']:.3f} | {r['at_cap_median']:.3f} |")
    print("\n".join(table))
    out = a.out or Path("docs/bench_results") / (
        f"target_reach_{a.task}_cpu_{datetime.date.today().isoformat()}.json")
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()}
    out.write_text(json.dumps({"settings": settings, "result": result, "table": table,
                               "provenance": provenance({"target_reach": settings})}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
