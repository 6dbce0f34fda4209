"""How far the SAC critic extrapolates off the prior after fitting a flat target, with and
without LayerNorm (writes docs/bench_results/critic_extrapolation_cpu_<date>.json).

The question behind it: on the sparse mazes, before any success, every target the critic
sees is flat in z (Q = the KL bonus only), so the only pull that moves π off the prior
is what the critic makes up away from the data. Both critics (agents/sac.QNetwork, the
README SAC demo's size: 64 wide, 4 Dense layers, pointmaze's 4 state dims and 5 skill dims)
are fitted to the same constant target on skills drawn like the prior's (tanh of
N(0, e^-0.65), π's log-std at initialisation in that demo). Read per critic, before and
after the fit, on held-out states:
- `slope_on_prior`: mean ‖∂Q/∂z‖ at prior-drawn skills;
- `gain_off_prior`: the mean over states of max_z Q(s, z) − Q(s, 0) over 1,024 uniform
  skills in (−1, 1)^5: how much better than the prior's mean skill the critic believes
  some other skill to be, which is what the policy loss (α·KL − Q) can climb toward.
It is a property of the networks on synthetic inputs, not a run: a mechanism reading.
"""
from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from dcsl_jax.agents.sac import QNetwork
from dcsl_jax.provenance import provenance

OBS_DIM, SKILL_DIM = 4, 5
PRIOR_LOG_STD = -0.65
TARGET = -0.7          # the LayerNorm demo's mean Q before any success


def prior_skills(key, n):
    return jnp.tanh(jnp.exp(PRIOR_LOG_STD) * jax.random.normal(key, (n, SKILL_DIM)))


def readings(net, params, key):
    ks, kz, ku = jax.random.split(key, 3)
    s = jax.random.normal(ks, (256, OBS_DIM))
    z = prior_skills(kz, 256)
    grad = jax.vmap(jax.grad(lambda zz, ss: net.apply(params, ss, zz)))(z, s)
    u = jax.random.uniform(ku, (1024, SKILL_DIM), minval=-1.0, maxval=1.0)
    q_u = jax.vmap(lambda ss: net.apply(params, jnp.broadcast_to(ss, (1024, OBS_DIM)), u))(s)
    q_0 = net.apply(params, s, jnp.zeros((256, SKILL_DIM)))
    return {"slope_on_prior": float(jnp.linalg.norm(grad, axis=-1).mean()),
            "gain_off_prior": float((q_u.max(axis=-1) - q_0).mean())}


def fit(net, params, key, steps, lr):
    opt = optax.adam(lr)

    def loss(p, s, z):
        return jnp.mean((net.apply(p, s, z) - TARGET) ** 2)

    @jax.jit
    def step(carry, k):
        p, o = carry
        ks, kz = jax.random.split(k)
        s = jax.random.normal(ks, (128, OBS_DIM))
        z = prior_skills(kz, 128)
        val, g = jax.value_and_grad(loss)(p, s, z)
        upd, o = opt.update(g, o, p)
        return (optax.apply_updates(p, upd), o), val

    (params, _), losses = jax.lax.scan(step, (params, opt.init(params)),
                                       jax.random.split(key, steps))
    return params, float(losses[-100:].mean())


def run(seeds: int, steps: int, lr: float) -> dict:
    out = {}
    for norm in ("none", "layer"):
        net = QNetwork(hidden=64, layers=4, norm=norm)
        rows = []
        for seed in range(seeds):
            k_init, k_fit, k_read = jax.random.split(jax.random.PRNGKey(seed), 3)
            params = net.init(k_init, jnp.zeros((1, OBS_DIM)), jnp.zeros((1, SKILL_DIM)))
            before = readings(net, params, k_read)
            params, final_loss = fit(net, params, k_fit, steps, lr)
            rows.append({"seed": seed, "init": before, "fitted": readings(net, params, k_read),
                         "final_mse": final_loss})
        out[norm] = rows
    return out


def summarize(result: dict) -> str:
    lines = ["| critic | when | slope on prior (mean over seeds) | gain off prior (mean, min–max) |",
             "|---|---|---|---|"]
    for norm, rows in result.items():
        for when in ("init", "fitted"):
            sl = [r[when]["slope_on_prior"] for r in rows]
            ga = [r[when]["gain_off_prior"] for r in rows]
            lines.append(f"| {norm} | {when} | {sum(sl) / len(sl):.3g} | "
                         f"{sum(ga) / len(ga):.3g} ({min(ga):.3g}–{max(ga):.3g}) |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    result = run(a.seeds, a.steps, a.lr)
    table = summarize(result)
    print(table)
    out = a.out or Path("docs/bench_results") / (
        f"critic_extrapolation_cpu_{datetime.date.today().isoformat()}.json")
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()}
    out.write_text(json.dumps({"settings": settings, "result": result, "table": table,
                               "provenance": provenance({"critic_extrapolation": settings})},
                              indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
