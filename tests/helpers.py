"""Helpers shared by the suite: tiny configs and datasets, and pytree equality."""
import jax
import numpy as np

from dcsl_jax.presets import get_config

TINY = {"model.hidden": 32, "model.rep_hidden": 16, "model.state_latent": 16, "train.batch_size": 16, "relabel.init_length": 6, "relabel.delta_min": 4, "relabel.delta_max": 12, "model.skill_dim": 3, "train.scan_steps": 5, "relabel.relabel_every": 10, "train.checkpoint_every": 10, "train.steps": 20, "relabel.relabel_chunk": 64}

# a downstream run in seconds: 8 episodes of 30 steps on 4 envs, tiny SAC
TINY_DOWNSTREAM = dict(episodes=8, num_envs=4, eval_every=4, eval_episodes=4,
                       episode_length=30, updates_per_episode=2, buffer_capacity=512,
                       sac=dict(batch_size=8, critic_hidden=16))


def tiny_config(**overrides):
    return get_config("pointmaze-medium", **{**TINY, **overrides})


def random_arrays(seed=0, n=300, obs_dim=4, action_dim=2, episode_lengths=None):
    """Random walk observations in episodes of the given lengths (default 60, 90, 150)."""
    rng = np.random.default_rng(seed)
    episode_lengths = episode_lengths or [60, 90, n - 150]
    timeouts = np.zeros(sum(episode_lengths), bool)
    timeouts[np.cumsum(episode_lengths) - 1] = True
    obs = np.cumsum(rng.normal(scale=0.1, size=(len(timeouts), obs_dim)), 0).astype(np.float32)
    actions = rng.uniform(-1, 1, (len(timeouts), action_dim)).astype(np.float32)
    return dict(observations=obs, actions=actions, timeouts=timeouts,
                rewards=np.zeros(len(timeouts), np.float32))


def leaves_equal(a, b) -> bool:
    """Same tree structure and every leaf exactly equal."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return (jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
            and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))
