"""Meta-World pick-place-v3 / peg-insert-side-v3 datasets of three qualities (ME, MR, RP).

The paper publishes no generator; we mimic its qualities with metaworld's own scripted policies
in metaworld's own CPU env (plain MuJoCo): ``me`` scripted + small Gaussian noise, ``mr``
scripted + OU and Gaussian noise with epsilon-random actions, ``rp`` segments of expert or
irrelevant behaviour with an expertise level sweeping 0 -> 1 over the episodes. 200-step
episodes (the task table's), a fresh MT1-distributed task per episode, all randomness from
``default_rng(seed)``. Also :func:`scripted_policy`, a jnp port of metaworld's policies for
batched MJX episodes. Procedure and measured qualities: docs/envs_metaworld.md, "Datasets".
"""

from __future__ import annotations

import pickle
import time
import warnings

import jax.numpy as jnp
import numpy as np

from dcsl_jax.tasks import ENVS

VERSION = 1
DEFAULT_EPISODES = {"me": 50, "mr": 150, "rp": 100}
QUALITIES = tuple(DEFAULT_EPISODES)
TASKS = ("pick-place-v3", "peg-insert-side-v3")
TASK_MIN_DIST = {"pick-place-v3": 0.15, "peg-insert-side-v3": 0.1}

ME_NOISE = 0.1
MR_OU_THETA, MR_OU_SIGMA, MR_GAUSS, MR_EPSILON = 0.15, 0.15, 0.1, 0.1
RP_SEGMENT = (10, 30)
RP_TARGET_PROB, RP_TOGGLE_PROB, RP_GAIN = 0.6, 0.1, 10.0
RP_TARGET_LOW = np.array([-0.3, 0.4, 0.05])
RP_TARGET_HIGH = np.array([0.3, 0.9, 0.3])


def env_episode_length(task: str) -> int:
    """The paper's 200-step horizon: the task table's episode length of ``task``'s env
    (metaworld's own limit is 500)."""
    return next(e.episode_length for e in ENVS.values() if e.kwargs.get("task") == task)


def _policy(task: str):
    from metaworld import policies

    return {"pick-place-v3": policies.SawyerPickPlaceV3Policy,
            "peg-insert-side-v3": policies.SawyerPegInsertionSideV3Policy}[task]()


def make_task_env(task: str):
    """metaworld's env class for ``task`` (v2 reward), not yet given a task."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return ALL_V3_ENVIRONMENTS[task]()


def sample_rand_vec(env, task: str, rng: np.random.Generator) -> np.ndarray:
    """A task vector (obj xyz, goal/box xyz) from the env's reset space with its rule.

    Metaworld's ``reset_model`` re-draws until the rule holds; with a frozen task vector
    it would loop forever, so the rule is applied here first.
    """
    space = env._random_reset_space
    while True:
        v = rng.uniform(space.low, space.high)
        if np.linalg.norm(v[:2] - v[3:5]) >= TASK_MIN_DIST[task]:
            return v


def set_task(env, task: str, rand_vec: np.ndarray) -> None:
    """Give metaworld's env the task ``rand_vec`` the way ``metaworld.MT1`` tasks do."""
    from metaworld.types import Task

    data = {"rand_vec": np.asarray(rand_vec, np.float64), "env_cls": type(env),
            "partially_observable": False}
    env.set_task(Task(env_name=task, data=pickle.dumps(data)))


# --------------------------------------------------------------------------- behaviours
class ExpertNoise:
    """Scripted action + N(0, std²)."""

    def __init__(self, std: float):
        self.std = std

    def reset(self, rng, episode_index, episodes):
        pass

    def __call__(self, expert_action, obs, rng):
        return expert_action + rng.normal(0.0, self.std, 4)


class MediumReplay:
    """Scripted action + OU noise + Gaussian noise; epsilon-random actions."""

    def reset(self, rng, episode_index, episodes):
        self.ou = np.zeros(4)

    def __call__(self, expert_action, obs, rng):
        self.ou = self.ou - MR_OU_THETA * self.ou + MR_OU_SIGMA * rng.normal(size=4)
        a = expert_action + self.ou + rng.normal(0.0, MR_GAUSS, 4)
        if rng.random() < MR_EPSILON:
            a = rng.uniform(-1.0, 1.0, 4)
        return a


class RandomToExpertPlay:
    """Segments of expert (prob. lambda) or irrelevant behaviour; lambda sweeps 0 -> 1."""

    def reset(self, rng, episode_index, episodes):
        self.level = episode_index / max(episodes - 1, 1)
        self.left = 0

    def _new_segment(self, rng):
        self.left = int(rng.integers(RP_SEGMENT[0], RP_SEGMENT[1] + 1))
        if rng.random() < self.level:
            self.mode = "expert"
        elif rng.random() < RP_TARGET_PROB:
            self.mode = "target"
            self.target = rng.uniform(RP_TARGET_LOW, RP_TARGET_HIGH)
            self.grip = float(rng.choice([-1.0, 1.0]))
        else:
            self.mode = "random"

    def __call__(self, expert_action, obs, rng):
        if self.left <= 0:
            self._new_segment(rng)
        self.left -= 1
        if self.mode == "expert":
            return expert_action + rng.normal(0.0, ME_NOISE, 4)
        if self.mode == "target":
            if rng.random() < RP_TOGGLE_PROB:
                self.grip = -self.grip
            return np.concatenate([RP_GAIN * (self.target - obs[:3]), [self.grip]])
        return rng.uniform(-1.0, 1.0, 4)


BEHAVIOURS = {"me": lambda: ExpertNoise(ME_NOISE), "mr": MediumReplay,
              "rp": RandomToExpertPlay}


# --------------------------------------------------------------------------- jnp port
def scripted_policy(task: str, xp=jnp):
    """A pure ``obs -> action`` port of metaworld's scripted policy for ``task``.

    ``SawyerPickPlaceV3Policy`` / ``SawyerPegInsertionSideV3Policy`` line by line (same
    branches, gains 10 / 25, no clipping -- the env clips), in ``xp`` (jnp: jit/vmap-able,
    for batched MJX episodes of our env, bench/metaworld_policy_success.py; numpy also
    works). The datasets above use metaworld's own policy objects. Tested against them.
    """
    def pick_place(obs):
        hand, gap, puck, goal = obs[:3], obs[3], obs[4:7], obs[-3:]
        target_puck = puck + xp.asarray([-0.005, 0.0, 0.0])
        far_xy = xp.linalg.norm(hand[:2] - target_puck[:2]) > 0.02
        above = (xp.abs(hand[2] - target_puck[2]) > 0.05) & (target_puck[-1] < 0.04)
        desired = xp.where(far_xy, target_puck + xp.asarray([0.0, 0.0, 0.1]),
                           xp.where(above, target_puck + xp.asarray([0.0, 0.0, 0.03]),
                                    xp.where(gap > 0.73, hand, goal)))
        grab = xp.where(xp.linalg.norm(hand - puck) < 0.07, 1.0, 0.0)
        return xp.concatenate([10.0 * (desired - hand), xp.reshape(grab, (1,))])

    def peg_insert(obs):
        hand, peg, goal = obs[:3], obs[4:7], obs[-3:]
        hole = xp.stack([xp.asarray(-0.35, obs.dtype), goal[1], xp.asarray(0.16, obs.dtype)])
        far_xy = xp.linalg.norm(hand[:2] - peg[:2]) > 0.04
        far_z = xp.abs(hand[2] - peg[2]) > 0.025
        unaligned = xp.linalg.norm(peg[1:] - hole[1:]) > 0.03
        desired = xp.where(far_xy, peg + xp.asarray([0.0, 0.0, 0.3]),
                           xp.where(far_z, peg,
                                    xp.where(unaligned, hole + xp.asarray([0.4, 0.0, 0.0]),
                                             hole)))
        release = far_xy | (xp.abs(hand[2] - peg[2]) > 0.15)
        grab = xp.where(release, -1.0, 0.6)
        return xp.concatenate([25.0 * (desired - hand), xp.reshape(grab, (1,))])

    return {"pick-place-v3": pick_place, "peg-insert-side-v3": peg_insert}[task]


# --------------------------------------------------------------------------- rollout
def run_episode(env, policy, behaviour, task, rng, episode_index, episodes, length=None):
    """One episode -> dict of per-step arrays (obs of s_t, a_t, r_t, success, goal)."""
    length = env_episode_length(task) if length is None else int(length)
    set_task(env, task, sample_rand_vec(env, task, rng))
    behaviour.reset(rng, episode_index, episodes)
    obs, _ = env.reset()
    goal = np.array(env._target_pos, np.float64)
    rows = {k: [] for k in ("observations", "actions", "rewards", "infos/success",
                            "infos/qpos", "infos/qvel")}
    for _ in range(length):
        rows["infos/qpos"].append(env.data.qpos.copy())
        rows["infos/qvel"].append(env.data.qvel.copy())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # metaworld's "Constant(s) may be too high"
            expert = policy.get_action(obs)
        a = np.clip(behaviour(expert, obs, rng), -1.0, 1.0).astype(np.float32)
        rows["observations"].append(obs)
        rows["actions"].append(a)
        obs, r, _, _, info = env.step(a)
        rows["rewards"].append(r)
        rows["infos/success"].append(info["success"])
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["infos/goal"] = np.repeat(goal[None], length, 0)
    return out


def episode_stats(success_rows: np.ndarray, returns: np.ndarray) -> dict:
    """Success rate (any step), final-step success rate, return mean/std/min/max."""
    any_s = success_rows.max(axis=1) > 0
    return {"episodes": int(len(returns)),
            "success_rate": float(any_s.mean()),
            "final_success_rate": float((success_rows[:, -1] > 0).mean()),
            "return_mean": float(returns.mean()), "return_std": float(returns.std()),
            "return_min": float(returns.min()), "return_max": float(returns.max())}


def generate(*, episodes: int | None = None, seed: int = 0, progress: bool = True,
             task: str = "pick-place-v3", quality: str = "me",
             episode_length: int | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """A seeded Meta-World dataset of ``quality`` for ``task``: (D4RL arrays, metadata).

    ``episodes`` None means the quality's default (ME 50, MR 150, RP 100).
    """
    from tqdm.auto import tqdm

    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    if quality not in QUALITIES:
        raise ValueError(f"quality must be one of {QUALITIES}, got {quality!r}")
    episodes = DEFAULT_EPISODES[quality] if episodes is None else int(episodes)
    episode_length = env_episode_length(task) if episode_length is None else int(episode_length)
    if episodes < 1 or episode_length < 2:
        raise ValueError("need episodes >= 1 and episode_length >= 2")
    rng = np.random.default_rng(seed)
    env, policy, behaviour = make_task_env(task), _policy(task), BEHAVIOURS[quality]()
    eps = []
    t0 = time.perf_counter()
    for i in tqdm(range(episodes), disable=not progress, unit="ep", desc=f"{task}-{quality}"):
        eps.append(run_episode(env, policy, behaviour, task, rng, i, episodes, episode_length))
    seconds = time.perf_counter() - t0
    env.close()
    arrays = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
    arrays["observations"] = arrays["observations"].astype(np.float32)
    arrays["actions"] = arrays["actions"].astype(np.float32)
    arrays["rewards"] = arrays["rewards"].astype(np.float32)
    arrays["infos/goal"] = arrays["infos/goal"].astype(np.float32)
    arrays["infos/success"] = arrays["infos/success"].astype(np.float32)
    n = episodes * episode_length
    arrays["terminals"] = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    timeouts[episode_length - 1::episode_length] = True
    arrays["timeouts"] = timeouts
    succ = np.stack([e["infos/success"] for e in eps])
    rets = np.array([e["rewards"].sum() for e in eps])
    meta = {"env": task, "quality": quality, "episodes": episodes,
            "episode_length": episode_length, "transitions": n,
            "obs_dim": 39, "paper_state_dims": "obs[:18]",
            "behaviour": _behaviour_params(quality),
            "success": episode_stats(succ, rets),
            "generation_seconds": round(seconds, 3),
            "steps_per_second": round(n / seconds, 1)}
    if quality == "rp":  # the sweep: stats per expertise quartile (episode order)
        q = np.array_split(np.arange(episodes), 4)
        meta["success_by_level_quartile"] = [episode_stats(succ[i], rets[i]) for i in q if len(i)]
    return arrays, meta


def _behaviour_params(quality: str) -> dict:
    if quality == "me":
        return {"gaussian_std": ME_NOISE}
    if quality == "mr":
        return {"ou_theta": MR_OU_THETA, "ou_sigma": MR_OU_SIGMA, "gaussian_std": MR_GAUSS,
                "epsilon_random": MR_EPSILON}
    return {"level": "linspace(0, 1, episodes)", "segment_steps": list(RP_SEGMENT),
            "expert_noise_std": ME_NOISE, "random_target_prob": RP_TARGET_PROB,
            "gripper_toggle_prob": RP_TOGGLE_PROB, "target_gain": RP_GAIN,
            "target_box": [RP_TARGET_LOW.tolist(), RP_TARGET_HIGH.tolist()]}


__all__ = ["generate", "run_episode", "sample_rand_vec", "set_task", "episode_stats",
           "scripted_policy",
           "env_episode_length", "DEFAULT_EPISODES", "VERSION"]
