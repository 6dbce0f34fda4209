"""Where the extraction step spends its time (issue #14), per component and per variant.

    python bench/extract_profile.py [--preset antmaze-large] [--steps 300] [--seeds 8]
        [--variants flat,flat-fused,...] [--components update,sample,...] [--quick]

Every row times one jitted `lax.scan` of `--steps` iterations (median of `--repeats` calls
after a compile call) on 1M synthetic states of the preset's dims (bench/extract_speed.py
`synthetic`), once for one seed and once vmapped over `--seeds` seeds (one dataset, each
seed its own parameters / batch / PRNG stream, as `make_extract`'s sweep). Components:

  update        the whole train step: `train_chunk` (sampling, forward, backward, Adam)
  sample        `sample_batch` alone: start indices, key offsets, the window gathers from
                the dataset (a checksum of the batch is carried so nothing is dropped)
  start_table   the valid-start table over all N states (once per chunk in training;
                per iteration here, lengths carried so it is not hoisted)
  embedding     forward + backward of L_embedding on a fixed batch: q (LSTM + head), the
                window BC decoder pi over B x delta_max steps, the skill prior p
  contrastive   forward + backward of L_contrastive (q, phi, psi, the B x B logits)
  target        forward + backward of L_target (q, E twice, O, T)
  skill_encoder forward + backward of q alone (the LSTM over the K key states + head)
  lstm          forward + backward of q's LSTM alone (`model.skill_features`, what q's
                head reads: the LSTM under the default skill_encoder)
  sgd           params - 1e-6 * grads per leaf: the update the gradient rows above carry
                (so that XLA cannot hoist their work out of the loop); subtract it
  adam          the optimizer update alone (`make_optimizer(cfg)` + apply_updates)

Each row also counts the kernels of its compiled program (`kernel_counts`, from the
optimized HLO): `kernels/step` is what one iteration of the scan launches (fusions,
custom calls such as cuBLAS gemms, unfused ops; nested loops times their trip counts),
plus the static counts of fusions, custom calls, matmuls, while loops and conditionals.
On the CPU the numbers only say that the code runs (`--quick`: tiny nets and data).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp
import optax

from common import timed, write_results
from common import synthetic, variant_overrides
from hlo import kernel_counts
from dcsl_jax.extraction.dcsl import losses
from dcsl_jax.presets import get_config
from dcsl_jax.data.dataset import sample_batch, start_table, valid_starts
from dcsl_jax.extraction.dcsl.model import skill_features
from dcsl_jax.extraction.dcsl.train import init_train_state, make_optimizer, train_chunk

COMPONENTS = ("update", "sample", "start_table", "embedding", "contrastive", "target",
              "skill_encoder", "lstm", "sgd", "adam")

# ---------------------------------------------------------------- kernel counts
def _grad_loop(loss):
    """Body of a gradient row: grads of `loss(params, batch, rng)`, then params -= 1e-6 g."""
    def body(carry, _):
        params, batch, rng = carry
        rng, key = jax.random.split(rng)
        grads = jax.grad(loss)(params, batch, key)
        params = jax.tree_util.tree_map(lambda p, g: p - 1e-6 * g, params, grads)
        return (params, batch, rng), None
    return body


def make_component(name: str, cfg, dataset):
    """(scan body, carry builder from a TrainState) of one profile row."""
    def draw(state):
        starts, count = start_table(valid_starts(dataset, state.lengths))
        return sample_batch(state.rng, dataset, state.lengths, starts, count, cfg)

    terms = {"embedding": losses.embedding_loss, "contrastive": losses.contrastive_loss,
             "target": losses.target_loss}
    if name in terms:
        loss = lambda p, b, k: terms[name](p, b, k, cfg)[0]
        return _grad_loop(loss), lambda s: (s.params, draw(s), s.rng)
    if name == "skill_encoder":
        return (_grad_loop(lambda p, b, k: jnp.sum(losses.encode_skill(p, b, k, cfg).z)),
                lambda s: (s.params, draw(s), s.rng))
    if name == "lstm":
        return (_grad_loop(lambda p, b, k: jnp.sum(skill_features(cfg, p, b.key_states))),
                lambda s: (s.params, draw(s), s.rng))
    if name == "sgd":
        def body(carry, _):
            params, scale = carry
            grads = jax.tree_util.tree_map(lambda p: scale * p, params)
            return (jax.tree_util.tree_map(lambda p, g: p - 1e-6 * g, params, grads),
                    scale * 0.999), None
        return body, lambda s: (s.params, jnp.float32(1.0))
    if name == "adam":
        opt = make_optimizer(cfg)

        def body(carry, _):
            params, opt_state, scale = carry
            grads = jax.tree_util.tree_map(lambda p: scale * p, params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state, scale * 0.999), None
        return body, lambda s: (s.params, s.opt_state, jnp.float32(1.0))
    if name == "sample":
        def body(carry, _):
            rng, lengths, starts, count, check = carry
            rng, key = jax.random.split(rng)
            b = sample_batch(key, dataset, lengths, starts, count, cfg)
            check = check + sum(jnp.sum(x) for x in (
                b.window_obs, b.window_actions, b.window_mask, b.key_states, b.key_actions,
                b.target_state, b.positive_state))
            return (rng, lengths, starts, count, check), None

        def carry(s):
            starts, count = start_table(valid_starts(dataset, s.lengths))
            return (s.rng, s.lengths, starts, count, jnp.float32(0.0))
        return body, carry
    if name == "start_table":
        def body(carry, _):
            lengths, check = carry
            starts, count = start_table(valid_starts(dataset, lengths))
            # never true, unknown to the compiler: keeps the table inside the loop
            lengths = jnp.where(starts[0] < 0, lengths + 1, lengths)
            return (lengths, check + count), None
        return body, lambda s: (s.lengths, jnp.int32(0))
    raise ValueError(f"unknown component {name!r}; known: {', '.join(COMPONENTS)}")


def build(name: str, cfg, dataset, states, steps: int, vmapped: bool):
    """(compiled fn, its argument) for one row; `states` has a leading seed axis."""
    if name == "update":
        chunk = lambda s: train_chunk(s, dataset, cfg, jnp.int32(cfg.chunk_steps))[0]
        fn = jax.vmap(chunk) if vmapped else chunk
        arg = states if vmapped else jax.tree_util.tree_map(lambda x: x[0], states)
    else:
        body, make_carry = make_component(name, cfg, dataset)
        run = lambda c: jax.lax.scan(body, c, None, length=steps)[0]
        fn = jax.vmap(run) if vmapped else run
        arg = jax.vmap(make_carry)(states) if vmapped else make_carry(
            jax.tree_util.tree_map(lambda x: x[0], states))
    compiled = jax.jit(fn).lower(arg).compile()
    return compiled, arg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="antmaze-large")
    ap.add_argument("--steps", type=int, default=300, help="scan iterations per timed call")
    ap.add_argument("--seeds", type=int, default=8, help="the vmapped rows' seed count (0: none)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n", type=int, default=1_000_000, help="dataset size")
    ap.add_argument("--variants", default="flat",
                    help="comma list, tokens as bench/extract_speed.py --variants")
    ap.add_argument("--components", default=",".join(COMPONENTS))
    ap.add_argument("--tag", default="", help="suffix of the JSON file name")
    ap.add_argument("--quick", action="store_true",
                    help="CPU smoke run: tiny nets, 20k states, 5 steps, 2 seeds")
    args = ap.parse_args()
    small = {}
    if args.quick:
        args.steps, args.repeats, args.n, args.seeds = 5, 1, 20_000, min(args.seeds, 2)
        small = {"model.hidden": 32, "model.rep_hidden": 16, "model.state_latent": 16, "train.batch_size": 32}
    rows = []
    for variant in args.variants.split(","):
        cfg = get_config(args.preset, **small, **variant_overrides(variant), relabel=dict(relabel_every=args.steps), train=dict(scan_steps=args.steps, checkpoint_every=args.steps, steps=10 * args.steps))
        dataset = synthetic(cfg, args.n)
        seeds = max(args.seeds, 1)
        states = jax.vmap(lambda k: init_train_state(k, cfg, dataset))(
            jax.random.split(jax.random.PRNGKey(0), seeds))
        for name in args.components.split(","):
            for vmapped in ((False, True) if args.seeds else (False,)):
                compiled, arg = build(name, cfg, dataset, states, args.steps, vmapped)
                first, med, _ = timed(compiled, arg, repeats=args.repeats)
                s = seeds if vmapped else 1
                rows.append({"variant": variant, "component": name, "seeds": s,
                             "us_per_step": 1e6 * med / args.steps,
                             "us_per_seed_step": 1e6 * med / args.steps / s,
                             "steps_per_s": args.steps / med, "first_call_s": first,
                             **kernel_counts(compiled.as_text())})
                print({k: rows[-1][k] for k in ("variant", "component", "seeds", "us_per_step",
                                                "kernels_per_step")}, flush=True)
    write_results("extract_profile" + (f"_{args.tag}" if args.tag else ""), rows,
                  {"preset": args.preset, "batch": cfg.train.batch_size, "dataset_size": args.n,
                   "steps": args.steps, "quick": args.quick})


if __name__ == "__main__":
    main()
