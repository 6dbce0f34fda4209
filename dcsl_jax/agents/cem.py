"""CEM over skill sequences: SkiMo's TD-MPC planner, pure and with static shapes.

The paper (appendix "Downstream RL", model-based part) plans with TD-MPC's CEM over
sequences of K skills in the latent space of the state encoder E, using the skill dynamics
T, a reward head R and a Q head, and executes the first skill. It gives no CEM settings;
every value is SkiMo's (`clvrai/skimo`, file named next to each CEMConfig field). `plan`
is one env's CEM (its steps and the static-shape horizon ramp in its docstring),
`plan_where` plans only the envs whose skill just ended, `sequence_score` is the score.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class CEMConfig:
    iterations: int = 6            # skimo config/algo/skimo.yaml: cem_iter
    num_samples: int = 512         # skimo.yaml: num_sample_traj
    num_policy: int = 25           # skimo.yaml: num_policy_traj
    num_elites: int = 64           # skimo.yaml: num_elites
    temperature: float = 0.5       # skimo.yaml: cem_temperature (multiplies the score)
    momentum: float = 0.1          # skimo.yaml: cem_momentum (weight of the OLD mean)
    init_std: float = 2.0          # skimo_agent.py plan(): std = 2.0 * ones
    max_std: float = 2.0           # skimo_agent.py plan(): clamp(new_std, min_std, 2)
    clip: float = 0.999            # skimo_agent.py plan(): clamp(sample, -0.999, 0.999)
    horizon: int = 10              # skimo.yaml: n_skill (max planning horizon K)
    # per task (tasks.Task.downstream_cem, DownstreamConfig.for_task): the ramps, the std
    # floor's end and the warm-up below take skimo_maze / skimo_kitchen.yaml's values
    horizon_steps: int = 25_000    # skimo.yaml: horizon_step (skimo_maze.yaml: 1e6)
    min_std_start: float = 0.5     # skimo.yaml: max_std (start of the std floor)
    min_std_end: float = 0.05      # skimo.yaml: min_std (skimo_maze/kitchen.yaml: 0.01)
    min_std_steps: int = 25_000    # skimo.yaml: std_step (skimo_maze.yaml: 1e6)
    # --- the CEM agent's acting and learning (agents/cem_agent.py) --------------------------
    score: str = "tdmpc"           # sequence_score's form ("tdmpc" | "paper"; its docstring)
    warmup_steps: int = 5000       # skimo.yaml: warm_up_step (skimo_maze.yaml: 50000)
    warmup_episodes: int | None = None  # act with the prior first; None: warmup_steps in
    #                                     whole episodes (cem_agent.warmup_episodes)
    warmup_burst: int | None = None  # updates at the end of the warm-up; None: SkiMo's
    #                                  count at our update ratio (cem_agent.warmup_burst)
    plan_all: bool = False         # True: plan every env at every low-level step
    plan_chunk: int | None = None  # envs planned per gather (None: max(1, E // 8))

    def __post_init__(self):
        if not 0 < self.num_elites <= self.num_samples + self.num_policy:
            raise ValueError("need 0 < num_elites <= num_samples + num_policy")
        if self.horizon < 1 or self.iterations < 1:
            raise ValueError("horizon and iterations must be >= 1")
        if self.score not in ("paper", "tdmpc"):
            raise ValueError("score must be 'paper' or 'tdmpc'")
        if self.warmup_steps < 0 or min(self.warmup_episodes or 0, self.warmup_burst or 0) < 0:
            raise ValueError("warmup_steps, warmup_episodes and warmup_burst must be >= 0")


def linear_schedule(start: float, end: float, steps: int, step) -> jax.Array:
    """start -> end linearly over `steps`, then constant (rolf's LinearDecay)."""
    frac = jnp.clip(jnp.asarray(step, jnp.float32) / max(steps, 1), 0.0, 1.0)
    return start + (end - start) * frac


def planning_horizon(ccfg: CEMConfig, step) -> jax.Array:
    """SkiMo's int(LinearDecay(1, n_skill, horizon_step)(step)): 1 ramped to K, floored.
    A traced int: every array keeps the maximum K (`plan`)."""
    h = linear_schedule(1.0, float(ccfg.horizon), ccfg.horizon_steps, step)
    return jnp.floor(h).astype(jnp.int32)


def min_std_schedule(ccfg: CEMConfig, step) -> jax.Array:
    """SkiMo's std floor LinearDecay(max_std, min_std, std_step)(step)."""
    return linear_schedule(ccfg.min_std_start, ccfg.min_std_end, ccfg.min_std_steps, step)


def sequence_score(h, zs, horizon, *, reward_fn: Callable, q_fn: Callable,
                   dynamics_fn: Callable, policy_fn: Callable | None = None,
                   gamma: float = 0.99, score: str = "tdmpc") -> jax.Array:
    """Score [N] of skill sequences zs [N, K, Z] from latent h [H], over `horizon` <= K steps.

    h_0 = h, h_{k+1} = dynamics_fn(h_k, z_k) (batched over N).
      "paper": sum_{k<horizon} Q(h_k, z_k)                          (the paper's Plan(s_t);
               its sum runs k = 0..K, i.e. over the K planned skills z_0..z_{K-1})
      "tdmpc": sum_{k<horizon} gamma^k R(h_k, z_k) + gamma^horizon Q(h_H, pi(h_H))
               (TD-MPC / SkiMo's estimate_value; pi is the policy's deterministic skill)
    reward_fn(h [N, H], z [N, Z]) -> [N]; q_fn likewise (the caller takes the twin min);
    policy_fn(h [N, H]) -> z [N, Z]. Steps >= horizon do not enter the score.

    The default is "tdmpc": SkiMo's code (`estimate_value`) uses it, the paper says it runs
    TD-MPC (via SkiMo), and it produced SkiMo's numbers; the paper's equation writes only
    the Q terms ("paper").
    """
    if score not in ("paper", "tdmpc"):
        raise ValueError("score must be 'paper' or 'tdmpc'")
    n, k_max, _ = zs.shape
    h0 = jnp.broadcast_to(h, (n,) + h.shape[-1:])
    zs_t = jnp.swapaxes(zs, 0, 1)                       # [K, N, Z]

    def step(hk, zk):
        term = q_fn(hk, zk) if score == "paper" else reward_fn(hk, zk)
        return dynamics_fn(hk, zk), (term, hk)

    h_last, (terms, hs) = jax.lax.scan(step, h0, zs_t)  # terms [K, N], hs [K, N, H]
    k = jnp.arange(k_max)
    live = (k < horizon).astype(terms.dtype)
    if score == "paper":
        return jnp.sum(live[:, None] * terms, 0)
    discounted = jnp.sum((live * gamma ** k)[:, None] * terms, 0)
    hs_all = jnp.concatenate([hs, h_last[None]], 0)      # h_0 .. h_K
    h_end = jnp.take(hs_all, horizon, axis=0, mode="clip")
    return discounted + gamma ** horizon * q_fn(h_end, policy_fn(h_end))


def shift_mean(prev_mean: jax.Array) -> jax.Array:
    """Warm start: the previous plan moved one skill ahead, a zero skill appended."""
    return jnp.concatenate([prev_mean[1:], jnp.zeros_like(prev_mean[:1])], 0)


def cem_iteration(ccfg: CEMConfig, score_fn: Callable, h, policy_seqs, mean, std, key,
                  horizon, min_std):
    """One CEM refit. Returns (mean, std, elite weights [E], elites [E, K, Z])."""
    eps = jax.random.normal(key, (ccfg.num_samples,) + mean.shape, mean.dtype)
    samples = jnp.clip(mean + std * eps, -ccfg.clip, ccfg.clip)
    zs = jnp.concatenate([samples, policy_seqs], 0)
    scores = score_fn(h, zs, horizon)
    elite_scores, idx = jax.lax.top_k(scores, ccfg.num_elites)
    elites = zs[idx]
    w = jax.nn.softmax(ccfg.temperature * (elite_scores - elite_scores.max()))
    new_mean = jnp.einsum("e,ekz->kz", w, elites)
    new_std = jnp.sqrt(jnp.einsum("e,ekz->kz", w, (elites - new_mean) ** 2))
    mean = ccfg.momentum * mean + (1.0 - ccfg.momentum) * new_mean
    std = jnp.clip(new_std, min_std, ccfg.max_std)
    return mean, std, w, elites


def plan(ccfg: CEMConfig, score_fn: Callable, policy_fn: Callable, h, rng, prev_mean,
         horizon, min_std, explore=True):
    """CEM plan for one env. Returns (z_first [Z], mean [K, Z]).

    SkiMo's `SkiMoMetaAgent.plan` (skimo_agent.py):
      1. `num_policy` sequences proposed by the policy (`policy_fn`, drawn once, reused by
         every iteration), and a mean warm-started from the previous plan shifted by one
         skill (`shift_mean`: mean[1:], then a ZERO last step -- SkiMo's
         `mean[:-1] = prev_mean[1:]` on a zero mean; zero is the centre of the
         tanh-squashed skill box); std = `init_std`.
      2. `iterations` times `cem_iteration`: `num_samples` Gaussian sequences around
         (mean, std), clipped to +-`clip`; score all samples + policy sequences; the
         `num_elites` best (lax.top_k) get softmax weights exp(temperature * (score -
         max)); the new mean and std are the weighted mean / std of the elites;
         mean <- momentum * mean + (1 - momentum) * new; std <- clip(new_std, min_std,
         max_std).
      3. The executed skill is the first step of ONE elite, drawn with the last
         iteration's weights (not the mean), plus std[0]-scaled Gaussian noise when
         exploring, clipped.

    Static shapes: SkiMo ramps the horizon from 1 to K (`planning_horizon`), which changes
    array shapes. Here every array has the maximum K and `horizon` is a traced int; the
    score ignores steps >= horizon (`sequence_score` masks them), so they do not change
    which sequences are elites and the plan's steps < horizon are what a horizon-long CEM
    would compute. The returned mean is zeroed at steps >= horizon, so its shift is
    SkiMo's warm start for an unchanged horizon. When the horizon has just grown SkiMo
    drops the warm start; we keep the shifted steps (the horizon grows a handful of times
    per run).

    Not jitted itself (score_fn and policy_fn are closures over the current model
    parameters): call it inside the jitted train function, or
    `jax.jit(functools.partial(plan, ccfg, score_fn, policy_fn))`; vmappable over envs
    (h [E, H], rng [E], prev_mean [E, K, Z]).

    score_fn(h [H], zs [N, K, Z], horizon) -> [N]  (must ignore steps >= horizon);
    policy_fn(h [H], rng) -> [K, Z]  one policy-proposed sequence (vmapped over keys);
    prev_mean [K, Z] the previous call's mean (a caller starting a new episode passes
    zeros);
    horizon: int (traced ok) <= K; min_std: the std floor (`min_std_schedule`);
    explore: add std[0] noise to the executed skill (SkiMo's is_train).
    """
    k_max = prev_mean.shape[0]
    k_pol, k_iter, k_pick, k_noise = jax.random.split(rng, 4)
    policy_seqs = jax.vmap(policy_fn, (None, 0))(h, jax.random.split(k_pol, ccfg.num_policy))
    mean = shift_mean(prev_mean)
    std = jnp.full_like(mean, ccfg.init_std)

    def body(carry, key):
        mean, std = carry
        mean, std, w, elites = cem_iteration(ccfg, score_fn, h, policy_seqs, mean, std,
                                             key, horizon, min_std)
        return (mean, std), (w, elites[:, 0])

    (mean, std), (ws, firsts) = jax.lax.scan(
        body, (mean, std), jax.random.split(k_iter, ccfg.iterations))
    pick = jax.random.categorical(k_pick, jnp.log(ws[-1]))
    noise = std[0] * jax.random.normal(k_noise, std[0].shape, std.dtype)
    z = firsts[-1, pick] + jnp.where(explore, noise, 0.0)
    live = (jnp.arange(k_max) < horizon)[:, None]
    return jnp.clip(z, -ccfg.clip, ccfg.clip), jnp.where(live, mean, 0.0)


def plan_where(ccfg: CEMConfig, score_fn: Callable, policy_fn: Callable, h, rngs,
               prev_mean, z, need, size: int, horizon, min_std, explore=True):
    """Plan only for the envs with need[e] (their skill just ended), at most `size` of them.

    h [E, H], rngs [E] keys (env e plans with rngs[e]), prev_mean [E, K, Z], z [E, Z] the
    current skills, need [E] bool. The first `size` needing envs (by index) are gathered
    with jnp.nonzero(size=...), planned with vmap, and scattered back; the other envs keep
    their z and mean. Returns (z [E, Z], mean [E, K, Z], planned [E] bool): an env with
    need but not planned (more than `size` needed it) is False in `planned` -- keep its
    request for the next step, or take size = E to plan every request.
    """
    num_envs = h.shape[0]
    idx = jnp.nonzero(need, size=size, fill_value=num_envs)[0]   # num_envs = "no env"
    take = lambda x: jnp.take(x, idx, axis=0, mode="clip")
    plan_one = lambda h_e, key, mean_e: plan(ccfg, score_fn, policy_fn, h_e, key, mean_e,
                                             horizon, min_std, explore)
    z_new, mean_new = jax.vmap(plan_one)(take(h), take(rngs), take(prev_mean))
    z = z.at[idx].set(z_new, mode="drop")
    mean = prev_mean.at[idx].set(mean_new, mode="drop")
    planned = jnp.zeros(num_envs, bool).at[idx].set(True, mode="drop")
    return z, mean, planned
