"""A small probe of the L_target / BC / normalisation readings (issue #14), on CPU.

For each variant, one short extraction (`extract.make_extract`, one seed), then:
  latent_norm       mean ||E(s_t)||_2 over the last chunk (E shrinking shows here)
  target_prediction the latent error of T (NOT comparable across E's: each has its own
                    latent space)
  hit_err           what skill execution uses, in raw units: mean over a held-out batch of
                    ||O(T(E(s_t), z))[dims] - s_{t+H_t}[dims]||_2 on the preset's
                    termination dims, z = tanh(mean of q) (skills.SkillSet.target)
  hit_rate          fraction of those windows with that error under the threshold
  bc_nll, action_mse, H_mean

    python experiments/archive/readings_probe.py --env pointmaze-medium --steps 1000 \
        --set model.hidden=128 --set train.batch_size=128

Prints one row per variant (a markdown table). Numbers of short runs on our generated
data: a direction, not a result.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses

import jax
import jax.numpy as jnp

from dcsl_jax.presets import get_config
from dcsl_jax.data import load_dataset
from dcsl_jax.data.dataset import sample_batch, start_table, valid_starts
from dcsl_jax.data.normalize import normalize
from dcsl_jax.extraction.dcsl.train import lengths_summary, make_extract
from dcsl_jax.extraction.dcsl.model import apply
from dcsl_jax.extraction.skillset import SkillSet

VARIANTS = {
    "online/sum (default)": {},
    "stop_grad/sum": {"model.target_encoder": "stop_grad"},
    "ema/sum": {"model.target_encoder": "ema"},
    "ema/mean": {"model.target_encoder": "ema", "loss.target_reduction": "mean"},
    "obs_norm": {"data.obs_norm": True},
    "bc mse": {"loss.bc_loss": "mse"},
}


def hit_error(cfg, state, dataset, rng):
    """Raw-unit error of the predicted target state on the termination dims."""
    starts, count = start_table(valid_starts(dataset, state.lengths))
    batch = sample_batch(rng, dataset, state.lengths, starts, count,
                         cfg.replace(train=dict(batch_size=1024)))
    skills = SkillSet.from_state(cfg, state)
    key_states = normalize(batch.key_states, skills.obs_norm)
    z = jnp.tanh(apply(cfg, state.params, "skill_encoder", key_states)[0])
    s_hat = skills.target(batch.key_states[:, 0], z)
    err = skills.distance(s_hat, batch.target_state)
    return float(jnp.mean(err)), float(jnp.mean(err < cfg.data.termination_threshold))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="pointmaze-medium")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    overrides = {}
    for item in args.set:
        key, raw = item.split("=", 1)
        try:
            overrides[key] = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            overrides[key] = raw
    every = max(args.steps // 2, 1)
    base = {"train.steps": args.steps, "relabel.relabel_every": every,
            "train.checkpoint_every": every, "train.scan_steps": min(100, every), **overrides}
    dataset = load_dataset(None, get_config(args.env, **base), progress=False)
    print("| variant | latent_norm first → last | target_prediction | reconstruction | "
          "hit_err | hit_rate | bc_nll | action_mse | H_mean |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.variants.split(","):
        cfg = get_config(args.env, **{**base, **VARIANTS[name]})
        state, m = jax.jit(make_extract(cfg, dataset))(jax.random.PRNGKey(args.seed))
        m = jax.device_get(m)
        err, rate = hit_error(cfg, state, dataset, jax.random.PRNGKey(123))
        h = float(lengths_summary(state.lengths, dataset)["H_mean"])
        print(f"| {name} | {m['latent_norm'][0]:.3f} → {m['latent_norm'][-1]:.3f} | "
              f"{m['target_prediction'][-1]:.4f} | {m['reconstruction'][-1]:.4f} | "
              f"{err:.3f} | {rate:.2f} | {m['bc_nll'][-1]:.3f} | {m['action_mse'][-1]:.4f} | "
              f"{h:.2f} |", flush=True)


if __name__ == "__main__":
    main()
