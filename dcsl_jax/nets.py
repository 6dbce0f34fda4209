"""Flax building blocks: MLP, LSTM sequence encoder, diagonal-Gaussian heads, KL terms.

"n-layer MLP with hidden h" (appendix C.1) is read as n Dense layers: n-1 hidden layers
of width h with the activation, then a linear output layer.
"""
from __future__ import annotations

from typing import Callable

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable] = {"elu": nn.elu, "relu": nn.relu, "tanh": jnp.tanh}


class MLP(nn.Module):
    hidden: int
    layers: int
    out: int
    activation: str = "elu"

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for i in range(self.layers - 1):
            x = act(nn.Dense(self.hidden, name=f"dense_{i}")(x))
        return nn.Dense(self.out, name=f"dense_{self.layers - 1}")(x)


def orthogonal_per_key(key, shape, dtype=jnp.float32):
    """flax's default recurrent-kernel init (`jax.nn.initializers.orthogonal()`), which
    under `vmap` over keys runs once per key (`lax.map`) instead of as one batched QR.

    Why: on XLA:CPU, jaxlib's LAPACK QR splits a batch over XLA's intra-op thread pool
    and blocks until its pieces finish. XLA runs independent ops concurrently on that
    same pool, so two batched QRs (the LSTMs' gate kernels of a vmapped init) can take
    every pool thread and wait on each other forever: `jit(vmap(init))` hung on the
    2-core CPU at the presets' sizes (docs/ARCHITECTURE.md, "Seed sweeps"). Unbatched,
    the values are the same as without vmap, bit for bit."""
    init = jax.nn.initializers.orthogonal()

    @jax.custom_batching.custom_vmap
    def one(k):
        return init(k, shape, dtype)

    @one.def_vmap
    def _per_key(axis_size, in_batched, k):
        if not in_batched[0]:
            return one(k), False
        return jax.lax.map(one, k), True

    return one(key)


def lstm_cell(features: int, name: str | None = None) -> nn.OptimizedLSTMCell:
    """flax's OptimizedLSTMCell with its own defaults, the recurrent kernels initialised
    by `orthogonal_per_key` (same values)."""
    return nn.OptimizedLSTMCell(features, recurrent_kernel_init=orthogonal_per_key, name=name)


class LSTMEncoder(nn.Module):
    """Runs an LSTM over a short sequence [..., T, D] and returns the last hidden state."""
    hidden: int

    @nn.compact
    def __call__(self, seq):
        cell = lstm_cell(self.hidden, name="cell")
        batch_shape = seq.shape[:-2]
        carry = cell.initialize_carry(jax.random.PRNGKey(0), batch_shape + (seq.shape[-1],))
        for t in range(seq.shape[-2]):          # K is 4 (or 10): unrolled, no scan overhead
            carry, _ = cell(carry, seq[..., t, :])
        return carry[1]


class GaussianHead(nn.Module):
    """MLP -> (mean, log_std) of a diagonal Gaussian, log_std clipped for stability."""
    hidden: int
    layers: int
    out: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, x):
        y = MLP(self.hidden, self.layers, 2 * self.out, "elu", name="mlp")(x)
        mean, log_std = jnp.split(y, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def normal(mean, log_std) -> distrax.MultivariateNormalDiag:
    return distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))


def kl_tanh_gaussians(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """KL(tanh N_p || tanh N_q) = KL(N_p || N_q): KL is invariant under the bijection tanh."""
    return normal(mean_p, log_std_p).kl_divergence(normal(mean_q, log_std_q))


def gaussian_log_prob(x, mean, log_std) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis."""
    return normal(mean, log_std).log_prob(x)



# ====================================================================== fast paths
# Pure functions over the parameter dicts that the modules above create (the layout of
# checkpoints never changes). They compute the same functions with fewer, larger kernels
# (Config.fused_heads) and/or bf16 matmul operands (Config.matmul_dtype); model.apply
# routes to them. Each is tested equal to its module (tests/extraction/test_speed_switches.py).
MATMUL_DTYPES = ("float32", "bfloat16")


def matmul(x: jax.Array, kernel: jax.Array, dtype: str = "float32") -> jax.Array:
    """x @ kernel over x's last axis; a kernel [n, i, o] multiplies x [n, ..., i] member-wise
    (one batched matmul for n stacked networks). "bfloat16" casts both operands to bf16
    and accumulates in float32 (the output is float32 either way)."""
    if kernel.ndim == 2:
        dims = (((x.ndim - 1,), (0,)), ((), ()))
    else:                                    # stacked: x [n, ..., i], kernel [n, i, o]
        lead = x.shape[1:-1]
        x = x.reshape((x.shape[0], -1, x.shape[-1]))
        dims = (((2,), (1,)), ((0,), (0,)))
    if dtype == "bfloat16":
        y = jax.lax.dot_general(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), dims,
                                preferred_element_type=jnp.float32)
    else:
        y = jax.lax.dot_general(x, kernel, dims)
    return y if kernel.ndim == 2 else y.reshape((kernel.shape[0],) + lead + (kernel.shape[-1],))


def mlp_layers(p: dict) -> list:
    """[(kernel, bias), ...] of an `MLP`'s parameter dict (dense_0, dense_1, ...)."""
    return [(p[f"dense_{i}"]["kernel"], p[f"dense_{i}"]["bias"]) for i in range(len(p))]


def mlp_forward(layers, x, activation: str = "elu", dtype: str = "float32"):
    """What `MLP` computes, from its `mlp_layers`; stacked layers ([n, i, o] kernels,
    [n, o] biases) run n networks on x [n, ..., i] at once."""
    act = ACTIVATIONS[activation]
    for i, (kernel, bias) in enumerate(layers):
        bias = bias if kernel.ndim == 2 else bias.reshape(
            (bias.shape[0],) + (1,) * (x.ndim - 2) + bias.shape[-1:])
        x = matmul(x, kernel, dtype) + bias
        if i < len(layers) - 1:
            x = act(x)
    return x


def stacked_mlp(members, activation: str = "elu", dtype: str = "float32"):
    """Several MLPs of the same depth on inputs of the same batch shape, as ONE batched
    MLP: `members` = [(layers, x), ...] -> [y, ...], each y what `mlp_forward(layers, x)`
    gives.

    Layer by layer the kernels are zero-padded to the widest input/output and stacked
    ([n, i_max, o_max]), the inputs zero-padded to the widest and stacked. The padding is
    exact: a padded input column meets zero kernel rows, a padded output column is cut
    off before the loss, so every real parameter gets the gradient it gets unstacked and
    the padding (a constant) gets none. Only the order of float sums can differ."""
    layers = [m[0] for m in members]
    depth = {len(ls) for ls in layers}
    if len(depth) != 1:
        raise ValueError(f"stacked MLPs need the same depth, got {sorted(depth)}")
    stacked = []
    for i in range(depth.pop()):
        kernels = [ls[i][0] for ls in layers]
        rows = max(k.shape[0] for k in kernels)
        cols = max(k.shape[1] for k in kernels)
        stacked.append((
            jnp.stack([jnp.pad(k, ((0, rows - k.shape[0]), (0, cols - k.shape[1])))
                       for k in kernels]),
            jnp.stack([jnp.pad(ls[i][1], (0, cols - ls[i][1].shape[0])) for ls in layers])))
    width = stacked[0][0].shape[1]
    pad = lambda x: jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, width - x.shape[-1])])
    y = mlp_forward(stacked, jnp.stack([pad(x) for _, x in members]), activation, dtype)
    return [y[j, ..., : ls[-1][0].shape[1]] for j, ls in enumerate(layers)]


def lstm_kernels(p: dict):
    """An `nn.OptimizedLSTMCell`'s parameters as its concatenated gate kernels (gates
    i, f, g, o as flax concatenates them): input kernel [D, 4H], recurrent kernel
    [H, 4H], bias [4H] (the recurrent dense's; the input dense has none)."""
    gates = "ifgo"
    return (jnp.concatenate([p[f"i{g}"]["kernel"] for g in gates], -1),
            jnp.concatenate([p[f"h{g}"]["kernel"] for g in gates], -1),
            jnp.concatenate([p[f"h{g}"]["bias"] for g in gates], -1))


def _lstm_update(gates, c):
    """flax OptimizedLSTMCell's gate arithmetic; c None = the zero carry (f * 0 dropped)."""
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    i, f, g, o = nn.sigmoid(i), nn.sigmoid(f), jnp.tanh(g), nn.sigmoid(o)
    c = i * g if c is None else f * c + i * g
    return c, o * jnp.tanh(c)


def lstm_last_hidden(p: dict, seq: jax.Array, dtype: str = "float32",
                     hoist: bool = True) -> jax.Array:
    """What `LSTMEncoder` computes: the last hidden state over seq [..., T, D] from a zero
    carry. `hoist=True` does the T input projections in ONE matmul (they do not depend on
    the recurrence) and skips the recurrent matmul at t = 0 (h0 @ W_h = 0 exactly, so the
    gates are the bias plus the input projection): T - 1 recurrent matmuls remain, and a
    single step (T = 1, the state encoder E) is one matmul. `hoist=False` is flax's cell
    step by step (two matmuls per step)."""
    w_in, w_h, bias = lstm_kernels(p)
    if hoist:
        x_proj = matmul(seq, w_in, dtype)                      # [..., T, 4H]
        c, h = _lstm_update(bias + x_proj[..., 0, :], None)
        for t in range(1, seq.shape[-2]):
            c, h = _lstm_update((matmul(h, w_h, dtype) + bias) + x_proj[..., t, :], c)
        return h
    h = c = jnp.zeros(seq.shape[:-2] + w_h.shape[:1], jnp.float32)
    for t in range(seq.shape[-2]):
        gates = (matmul(h, w_h, dtype) + bias) + matmul(seq[..., t, :], w_in, dtype)
        c, h = _lstm_update(gates, c)
    return h
