"""Variable-length skill execution: where skills end, what a skill transition holds, and
MJX against plain MuJoCo (agents/skill_env.py)."""
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcsl_jax.agents import skill_env as se
from dcsl_jax.agents.env_batch import HostBatch, task_envs
from dcsl_jax.envs.wrappers import EpisodeWrapper, SuccessTermination
from dcsl_jax.envs.pointmaze import PointMaze
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import tiny_config


class HandSkills(struct.PyTreeNode):
    """The SkillSet interface with hand-set pieces (a pytree, as SkillSet): the action is
    z itself, the target is s0 + offset, reached on `dims` within `threshold`."""
    offset: jax.Array
    dims: tuple = struct.field(pytree_node=False, default=(0,))
    threshold: float = struct.field(pytree_node=False, default=0.05)
    obs_dim, skill_dim, max_skill_steps = 4, 2, 30

    @classmethod
    def make(cls, offset, dims=(0,), threshold=0.05):
        return cls(np.asarray(offset, np.float32), tuple(dims), threshold)

    def observe(self, obs):
        return obs

    def target(self, obs, z):
        return obs + self.offset

    skill_target = target

    def act(self, obs, z, rng=None):
        return z

    def reached(self, s_hat, obs):
        d = jnp.asarray(self.dims)
        return jnp.linalg.norm(s_hat[..., d] - obs[..., d], axis=-1) < self.threshold


PUSH_X = se.stateless(lambda obs, rng: jnp.tile(jnp.array([[0.6, 0.0]]), (obs.shape[0], 1)))


def _env(episode_length, terminate=True, goal_cell=(6, 6)):
    """A batch of plain-MuJoCo PointMaze envs (the reference of the MJX path)."""
    maze = PointMaze("medium", backend="mujoco", start_cell=(1, 1), goal_cell=goal_cell)
    if terminate:
        maze = SuccessTermination(maze)
    return HostBatch(EpisodeWrapper(maze, episode_length))


def _reference_durations(env, key, skills, steps, cap):
    """The rule written out for one env in a plain loop: (durations, summed rewards,
    per-step rewards)."""
    env = env.env                     # the batch's one env object
    state = env.reset(key)
    durations, sums, rewards = [], [], []
    s0, n, total = np.asarray(state.obs), 0, 0.0
    for _ in range(steps):
        state = env.step(state, np.array([0.6, 0.0]))
        n, total = n + 1, total + float(state.reward)
        rewards.append(float(state.reward))
        obs = np.asarray(state.obs)
        hit = np.linalg.norm((s0 + skills.offset)[list(skills.dims)] - obs[list(skills.dims)])
        if hit < skills.threshold or n >= cap or float(state.done) > 0:
            durations.append(n)
            sums.append(total)
            s0, n, total = obs, 0, 0.0
            if float(state.done) > 0:
                break
    return durations, sums, rewards


def _valid_rows(out, env_index):
    valid = np.asarray(out.valid[:, env_index])
    pick = lambda x: np.asarray(x[:, env_index])[valid]
    return {k: pick(getattr(out.transition, k)) for k in
            ("duration", "reward", "terminal", "obs", "next_obs")}


def test_skill_ends_when_the_target_threshold_is_crossed():
    skills = HandSkills.make(offset=[0.15, 0, 0, 0], threshold=0.05)
    env = _env(60)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    _, out = se.rollout(env, skills, PUSH_X, keys, jax.random.PRNGKey(0), 60, 30)
    for i in range(2):
        rows = _valid_rows(out, i)
        want, _, _ = _reference_durations(env, keys[i], skills, 60, 30)
        assert list(rows["duration"].astype(int)) == want
        assert min(want) < 30            # some skill ended on the threshold, not the cap
        # every skill but the last (cut by the time limit) ended within the threshold
        hit = np.abs(rows["next_obs"][:, 0] - (rows["obs"][:, 0] + 0.15)) < 0.05
        assert hit[:-1].all() and sum(want) == 60


def test_skill_ends_at_the_step_cap_and_at_the_episode_end():
    skills = HandSkills.make(offset=[100.0, 0, 0, 0])   # never reached
    env = _env(50, terminate=False)
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    carry, out = se.rollout(env, skills, PUSH_X, keys, jax.random.PRNGKey(0), 50, 12)
    for i in range(3):
        rows = _valid_rows(out, i)
        np.testing.assert_array_equal(rows["duration"], [12, 12, 12, 12, 2])
        np.testing.assert_array_equal(rows["terminal"], 0.0)   # time limit: bootstrap
    np.testing.assert_array_equal(se.episode_stats(carry, 50)["skills"], 5.0)
    assert not np.asarray(carry.alive).any()


def test_termination_at_success_is_terminal_and_stops_the_env():
    # the goal is the cell right of the start: pushing +x reaches it
    skills = HandSkills.make(offset=[100.0, 0, 0, 0])
    env = _env(200, goal_cell=(1, 2))
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    carry, out = se.rollout(env, skills, PUSH_X, keys, jax.random.PRNGKey(0), 200, 30)
    stats = se.episode_stats(carry, 200)
    for i in range(2):
        rows = _valid_rows(out, i)
        want, sums, _ = _reference_durations(env, keys[i], skills, 200, 30)
        assert list(rows["duration"].astype(int)) == want
        assert rows["terminal"][-1] == 1.0 and (rows["terminal"][:-1] == 0).all()
        assert rows["reward"][-1] == 1.0
        assert stats["timesteps"][i] == sum(want) < 200
        assert int(np.asarray(out.valid[:, i]).sum()) == len(want)   # nothing after the end
    np.testing.assert_array_equal(stats["success"], 1.0)


def test_summed_reward_equals_the_low_level_rewards():
    # continuing task (no termination): the ball passes through the goal region, where
    # the sparse reward is 1 on several consecutive steps
    skills = HandSkills.make(offset=[0.3, 0, 0, 0], threshold=0.05)
    env = _env(120, terminate=False, goal_cell=(1, 2))
    keys = jax.random.split(jax.random.PRNGKey(6), 2)
    carry, out = se.rollout(env, skills, PUSH_X, keys, jax.random.PRNGKey(0), 120, 30)
    for i in range(2):
        rows = _valid_rows(out, i)
        _, sums, rewards = _reference_durations(env, keys[i], skills, 120, 30)
        np.testing.assert_allclose(rows["reward"], sums)
        assert sum(rewards) >= 2 and rows["reward"].max() >= 2   # a multi-step sum was tested
        np.testing.assert_allclose(float(carry.episode_return[i]), sum(rewards))


def test_mjx_and_plain_mujoco_give_the_same_skill_transitions():
    cfg = tiny_config(relabel=dict(delta_max=12))
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
    policy = se.stateless(lambda obs, rng: jax.random.uniform(
        rng, (obs.shape[0], cfg.model.skill_dim), minval=-1, maxval=1))
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    outs = {}
    for backend in ("mjx", "mujoco"):
        envs = task_envs("pointmaze-medium", backend, None)
        run = lambda k, r: se.rollout(envs, skills, policy, k, r, 40, cfg.relabel.delta_max)
        outs[backend] = (jax.jit(run) if backend == "mjx" else run)(keys, jax.random.PRNGKey(2))
    (_, mjx_out), (_, c_out) = outs["mjx"], outs["mujoco"]
    np.testing.assert_array_equal(np.asarray(mjx_out.valid), np.asarray(c_out.valid))
    for name in ("duration", "reward", "terminal"):
        np.testing.assert_array_equal(np.asarray(getattr(mjx_out.transition, name)),
                                      np.asarray(getattr(c_out.transition, name)))
    for name in ("obs", "next_obs", "z"):
        np.testing.assert_allclose(np.asarray(getattr(mjx_out.transition, name)),
                                   np.asarray(getattr(c_out.transition, name)), atol=1e-4)


def test_skillset_reached_uses_the_preset_dims_and_threshold():
    cfg = tiny_config()   # pointmaze: dims (0, 1), threshold 0.1
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
    s_hat = jnp.array([[1.0, 1.0, 0.0, 0.0]] * 3)
    obs = jnp.array([[1.06, 1.06, 9.0, 9.0],      # 0.085 on x, y; velocity dims ignored
                     [1.08, 1.08, 0.0, 0.0],      # 0.113
                     [1.0, 1.0, -5.0, 5.0]])
    np.testing.assert_array_equal(np.asarray(skills.reached(s_hat, obs)), [True, False, True])
    assert skills.observe(jnp.zeros((2, 39))).shape == (2, 4)


def test_why_each_skill_ended_is_logged_with_its_duration():
    """Never-reached targets: four skills end at the cap (12), the last at the episode
    end (2 steps); a reachable target: skills end on it."""
    env = _env(50, terminate=False)
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    _, out = se.rollout(env, HandSkills.make(offset=[100.0, 0, 0, 0]), PUSH_X, keys,
                        jax.random.PRNGKey(0), 50, 12)
    stats = se.skill_end_stats(out)
    np.testing.assert_allclose([stats["ended_cap"], stats["ended_episode_end"],
                                stats["ended_target"]], [0.8, 0.2, 0.0])
    np.testing.assert_allclose(stats["skill_duration"], 10.0)          # (4 * 12 + 2) / 5
    hist = np.asarray(se.duration_histogram(out, 12))
    assert hist.shape == (3, 13) and hist[1, 12] == 12 and hist[2, 2] == 3 and hist.sum() == 15
    _, out = se.rollout(_env(60), HandSkills.make(offset=[0.15, 0, 0, 0]), PUSH_X, keys[:1],
                        jax.random.PRNGKey(0), 60, 30)
    assert se.skill_end_stats(out)["ended_target"] > 0.5


def _hand_out(valid, reward, duration, z):
    """A StepOut [T, E] built by hand: obs = the step index t in every dim."""
    valid = jnp.asarray(valid, bool)
    t_steps, e = valid.shape
    obs = jnp.broadcast_to(jnp.arange(t_steps, dtype=jnp.float32)[:, None, None], (t_steps, e, 3))
    tr = se.SkillTransition(obs=obs, z=jnp.asarray(z, jnp.float32), next_obs=obs + 1.0,
                            reward=jnp.asarray(reward, jnp.float32),
                            terminal=jnp.zeros(valid.shape),
                            duration=jnp.asarray(duration, jnp.float32))
    return se.StepOut(transition=tr, valid=valid, reason=jnp.zeros(valid.shape, jnp.int32))


def test_discounted_return_weights_each_executed_skill_by_its_place():
    # env 0: skills end at t = 1, 2, 4 (rewards 1, 2, 4; durations 2, 1, 2);
    # env 1: one skill at t = 3 (reward 5, duration 4); rows where valid is 0 carry noise
    valid = [[0, 0], [1, 0], [1, 0], [0, 1], [1, 0]]
    reward = [[9, 9], [1, 9], [2, 9], [9, 5], [4, 9]]
    duration = [[7, 7], [2, 7], [1, 7], [7, 4], [2, 7]]
    out = _hand_out(valid, reward, duration, np.zeros((5, 2, 2)))
    g = 0.5
    per_skill = se.discounted_return(out, g, per_skill=True)
    by_steps = se.discounted_return(out, g, per_skill=False)
    np.testing.assert_allclose(per_skill, [1 + g * 2 + g ** 2 * 4, 5.0], rtol=1e-6)
    np.testing.assert_allclose(by_steps, [1 + g ** 2 * 2 + g ** 3 * 4, 5.0], rtol=1e-6)


def test_first_skill_is_each_episodes_first_executed_one():
    valid = [[0, 1], [1, 0], [1, 1]]
    z = np.arange(12, dtype=np.float32).reshape(3, 2, 2)
    obs0, z0 = se.first_skill(_hand_out(valid, np.zeros((3, 2)), np.ones((3, 2)), z))
    np.testing.assert_array_equal(obs0[:, 0], [1.0, 0.0])      # the step index t
    np.testing.assert_array_equal(z0, [z[1, 0], z[0, 1]])
