"""The downstream agents' per-task settings reach DownstreamConfig.for_task from the task
table: the model batch of table C.2, SkiMo's maze / kitchen values (target KL, fixed
alpha, warm-up, schedules), SPiRL's kitchen critic depth; explicit settings win."""
import jax
import jax.numpy as jnp
import pytest

from dcsl_jax.agents import cem_agent
from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.sac import QNetwork
from dcsl_jax.tasks import TASKS

MAZES = [n for n in TASKS if n.startswith(("pointmaze", "antmaze"))]
PICKPLACE = [n for n in TASKS if n.startswith(("pickplace", "peginsert"))]


@pytest.mark.parametrize("task, batch", [("antmaze-medium", 256), ("kitchen", 256),
                                         ("pickplace-me", 128), ("peginsert-rp", 128)])
def test_model_batch_is_table_c2s_downstream_batch(task, batch):
    d = DownstreamConfig.for_task(task, agent="cem")
    assert d.model.batch_size == batch == d.sac.batch_size


def test_skimo_target_kl_and_alpha_per_task():
    for name in MAZES:                        # skimo_maze.yaml: target_divergence 3
        m = DownstreamConfig.for_task(name).model
        assert (m.target_kl, m.fixed_alpha) == (3.0, None), name
    k = DownstreamConfig.for_task("kitchen").model      # skimo_kitchen.yaml
    assert (k.target_kl, k.fixed_alpha) == (5.0, 0.5)
    for name in PICKPLACE:                    # no SkiMo config: skimo.yaml's
        m = DownstreamConfig.for_task(name).model
        assert (m.target_kl, m.fixed_alpha) == (1.0, None), name


def test_skimo_warmup_and_schedules_per_task():
    maze = DownstreamConfig.for_task("pointmaze-medium", agent="cem")
    c = maze.cem
    assert (c.warmup_steps, c.horizon_steps, c.min_std_steps, c.min_std_end) == (
        50_000, 1_000_000, 1_000_000, 0.01)
    assert cem_agent.warmup_episodes(maze) == 84          # ceil(50000 / 600)
    assert cem_agent.warmup_burst(maze) == 84 * 22         # x 22 updates per episode
    assert cem_agent.warmup_burst(DownstreamConfig.for_task(
        "pointmaze-medium", updates_per_episode=3)) == 3 * 84
    kitchen = DownstreamConfig.for_task("kitchen", agent="cem")
    assert (kitchen.cem.warmup_steps, kitchen.cem.horizon_steps,
            kitchen.cem.min_std_end) == (5000, 25_000, 0.01)
    assert cem_agent.warmup_episodes(kitchen) == 18        # ceil(5000 / 280)
    pick = DownstreamConfig.for_task("pickplace-rp").cem
    assert (pick.warmup_steps, pick.min_std_end) == (5000, 0.05)


def test_spirl_kitchen_critic_has_seven_dense_layers():
    """hrl/kitchen/base_conf.py hl_critic_params n_layers=5 (input + 5 + head); the mazes'
    n_layers=2 -> 4."""
    def dense_layers(task):
        scfg = DownstreamConfig.for_task(task).sac
        net = QNetwork(scfg.critic_hidden, scfg.critic_layers, scfg.critic_activation)
        params = jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.zeros((1, 30)),
                                jnp.zeros((1, 5)))["params"]
        return len(params)
    assert dense_layers("kitchen") == 7
    assert dense_layers("antmaze-large") == dense_layers("pointmaze-medium") == 4


def test_explicit_settings_win_and_round_trip():
    d = DownstreamConfig.for_task("kitchen", sac={"critic_layers": 3},
                                  cem={"min_std_end": 0.2},
                                  model={"batch_size": 8, "fixed_alpha": None})
    assert (d.sac.critic_layers, d.cem.min_std_end, d.model.batch_size,
            d.model.fixed_alpha, d.model.target_kl) == (3, 0.2, 8, None, 5.0)
    assert DownstreamConfig.from_json(d.to_json()) == d
