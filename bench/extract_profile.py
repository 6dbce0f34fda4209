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
  lstm          forward + backward of q's LSTM alone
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
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp
import optax

from common import timed, write_results
from extract_speed import synthetic, variant_overrides
from dcsl_jax import nets
from dcsl_jax.extraction.dcsl import losses
from dcsl_jax.config import get_config
from dcsl_jax.data.dataset import sample_batch, start_table, valid_starts
from dcsl_jax.extraction.dcsl.train import init_train_state, make_optimizer, train_chunk
from dcsl_jax.extraction.dcsl.model import DCSLModel, uses_fast_path

COMPONENTS = ("update", "sample", "start_table", "embedding", "contrastive", "target",
              "skill_encoder", "lstm", "sgd", "adam")

# ---------------------------------------------------------------- kernel counts
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = .*? ([a-z][a-z0-9\-]*)\((.*)$")
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
         "add-dependency", "opt-barrier", "partition-id", "replica-id", "domain"}


def _computations(hlo: str) -> tuple[dict, str]:
    """{name: [instruction lines]} of an HLO module's text, and the entry's name."""
    comps, entry, name = {}, None, None
    for line in hlo.splitlines():
        head = re.match(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line)
        if head and not line.startswith(" "):
            name = head.group(2)
            comps[name] = []
            entry = name if head.group(1) else entry
        elif line.startswith("}"):
            name = None
        elif name is not None and " = " in line:
            comps[name].append(line)
    return comps, entry


def kernel_counts(hlo: str) -> dict:
    """Kernel counts of an optimized HLO module (`jit(f).lower(...).compile().as_text()`).

    The computations that run as a sequence of kernels are the entry and what while /
    conditional / call ops run; in them every op is one kernel except tuple plumbing
    (parameter, constant, get-tuple-element, tuple, bitcast, ...) and the control ops
    themselves. `kernels_per_step`: the kernels one iteration of the main loop (the entry's
    while with the largest known trip count, i.e. the train chunk's scan) launches,
    counting a nested while as trip count x (body + condition) and a conditional as its
    largest branch. The static counts (`fusions`, `custom_calls`, `matmuls`, `while_loops`,
    `conditionals`, `kernels`) are over all those computations, each counted once;
    `matmuls` are the kernels that multiply matrices: a dot, a fusion holding one (XLA:GPU's
    Triton gemms, XLA:CPU's library fusions) or a cuBLAS gemm custom call."""
    comps, entry = _computations(hlo)
    parsed = {}
    for name, lines in comps.items():
        ops = []
        for line in lines:
            m = _INSTR.match(line)
            if m:
                ops.append((m.group(2), m.group(3)))
        parsed[name] = ops

    def refs(rest: str, *keys) -> list:
        out = []
        for key in keys:
            m = re.search(key + r"=\{?([^}=]*?)\}?(?:,\s*[a-z_]+=|$)", rest)
            if m:
                out += [r.strip().lstrip("%") for r in m.group(1).split(",") if r.strip()]
        return out

    def trips(rest: str) -> int:
        m = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', rest)
        return int(m.group(1)) if m else 1

    static = dict(fusions=0, custom_calls=0, matmuls=0, while_loops=0, conditionals=0,
                  kernels=0)
    seen = set()

    def has_dot(name: str) -> bool:
        return any(op in ("dot", "convolution") or (op == "fusion" and any(
            has_dot(c) for c in refs(rest, "calls"))) for op, rest in parsed.get(name, []))

    def is_matmul(op: str, rest: str) -> bool:
        if op in ("dot", "convolution"):
            return True
        if op == "custom-call":
            target = re.search(r'custom_call_target="([^"]*)"', rest)
            return bool(target) and any(k in target.group(1).lower() for k in ("gemm", "matmul"))
        return op == "fusion" and any(has_dot(c) for c in refs(rest, "calls"))

    def visit(name: str, tally: bool = True) -> int:
        """Kernels one run of computation `name` launches; with `tally`, adds its ops to
        `static` the first time it is seen."""
        first = tally and name not in seen
        seen.add(name)
        launched = 0
        for op, rest in parsed.get(name, []):
            if op == "while":
                body, cond = refs(rest, "body")[0], refs(rest, "condition")[0]
                launched += trips(rest) * (visit(body, tally) + visit(cond, tally))
                static["while_loops"] += first
            elif op == "conditional":
                branches = refs(rest, "branch_computations") or refs(
                    rest, "true_computation", "false_computation")
                launched += max((visit(b, tally) for b in branches), default=0)
                static["conditionals"] += first
            elif op == "call":
                launched += sum(visit(c, tally) for c in refs(rest, "to_apply"))
            elif op not in _FREE:
                launched += 1
                if first:
                    static["kernels"] += 1
                    static["fusions"] += op == "fusion"
                    static["custom_calls"] += op == "custom-call"
                    static["matmuls"] += is_matmul(op, rest)
        return launched

    total = visit(entry)
    main = [(trips(rest), refs(rest, "body")[0], refs(rest, "condition")[0])
            for op, rest in parsed.get(entry, []) if op == "while"]
    per_step = 0
    if main:
        _, body, cond = max(main)
        per_step = visit(body, False) + visit(cond, False)
    return {"kernels_per_step": per_step, "kernels_per_call": total, **static}


# ---------------------------------------------------------------- the timed loops
def lstm_features(cfg, params, key_states):
    """q's LSTM alone (the modules' LSTMEncoder, or nets' fast path under the switches)."""
    if uses_fast_path(cfg):
        return nets.lstm_last_hidden(params["params"]["key_state_lstm"]["cell"], key_states,
                                     cfg.matmul_dtype, hoist=cfg.fused_lstm)
    return DCSLModel(cfg).apply(params, key_states, method=lambda m, ks: m.key_state_lstm(ks))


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
        return (_grad_loop(lambda p, b, k: jnp.sum(lstm_features(cfg, p, b.key_states))),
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
        small = dict(hidden=32, rep_hidden=16, state_latent=16, batch_size=32)
    rows = []
    for variant in args.variants.split(","):
        cfg = get_config(args.preset, scan_steps=args.steps, relabel_every=args.steps,
                         checkpoint_every=args.steps, steps=10 * args.steps,
                         **small, **variant_overrides(variant))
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
                  {"preset": args.preset, "batch": cfg.batch_size, "dataset_size": args.n,
                   "steps": args.steps, "quick": args.quick})


if __name__ == "__main__":
    main()
