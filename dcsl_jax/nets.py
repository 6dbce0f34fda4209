"""The networks' building blocks: MLP, LSTM, diagonal-Gaussian heads, KL terms, the EMA
blend of a target network.

Each network is a pure function of its parameter dict (`mlp_forward`, `gaussian_head`,
`lstm_last_hidden`, `stacked_mlp`, all through `matmul`). The Flax modules (`MLP`,
`GaussianHead`, `LSTMEncoder`, `LSTMCellParams`) add the parameters, with the names,
shapes and initialisers of flax's `Dense` and `OptimizedLSTMCell`: checkpoints written
before load unchanged and a key draws the values it drew before.

"n-layer MLP with hidden h" (appendix C.1) is read as n Dense layers: n-1 hidden layers
of width h with the activation, then a linear output layer.
"""
from __future__ import annotations

from typing import Callable

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.linen.recurrent import DenseParams

ACTIVATIONS: dict[str, Callable] = {"elu": nn.elu, "relu": nn.relu, "tanh": jnp.tanh}
MATMUL_DTYPES = ("float32", "bfloat16")
LSTM_GATES = "ifgo"                       # the order flax concatenates the gate kernels in


# ====================================================================== pure functions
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
    """The MLP of `layers` ([(kernel, bias), ...], `mlp_layers`): the activation after every
    layer but the last. Stacked layers ([n, i, o] kernels, [n, o] biases) run n networks on
    x [n, ..., i] at once."""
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


def mean_log_std(y, log_std_min: float, log_std_max: float):
    """A Gaussian head's output y = [mean, log_std] split, log_std clipped for stability."""
    mean, log_std = jnp.split(y, 2, axis=-1)
    return mean, jnp.clip(log_std, log_std_min, log_std_max)


def gaussian_head(p: dict, x, log_std_min: float, log_std_max: float,
                  dtype: str = "float32"):
    """(mean, log_std) of a `GaussianHead`'s parameter dict: its ELU MLP, then split."""
    y = mlp_forward(mlp_layers(p["mlp"]), x, "elu", dtype)
    return mean_log_std(y, log_std_min, log_std_max)


def lstm_kernels(p: dict):
    """An LSTM cell's parameters (`LSTMCellParams`) as its concatenated gate kernels, gates
    i, f, g, o as flax concatenates them: input kernel [D, 4H], recurrent kernel [H, 4H],
    bias [4H] (the recurrent dense's; the input dense has none)."""
    return (jnp.concatenate([p[f"i{g}"]["kernel"] for g in LSTM_GATES], -1),
            jnp.concatenate([p[f"h{g}"]["kernel"] for g in LSTM_GATES], -1),
            jnp.concatenate([p[f"h{g}"]["bias"] for g in LSTM_GATES], -1))


def _lstm_update(gates, c):
    """flax OptimizedLSTMCell's gate arithmetic; c None = the zero carry (f * 0 dropped)."""
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    i, f, g, o = nn.sigmoid(i), nn.sigmoid(f), jnp.tanh(g), nn.sigmoid(o)
    c = i * g if c is None else f * c + i * g
    return c, o * jnp.tanh(c)


def lstm_last_hidden(p: dict, seq: jax.Array, dtype: str = "float32",
                     hoist: bool = True) -> jax.Array:
    """The last hidden state of the LSTM cell `p` run over seq [..., T, D] from a zero
    carry. `hoist=False` is flax's OptimizedLSTMCell step by step (two matmuls per step).
    `hoist=True` does the T input projections in ONE matmul (they do not depend on the
    recurrence) and skips the recurrent matmul at t = 0 (h0 @ W_h = 0 exactly, so the
    gates are the bias plus the input projection): T - 1 recurrent matmuls remain, and a
    single step (T = 1) is one matmul; the same function, up to the order of float sums."""
    w_in, w_h, bias = lstm_kernels(p)
    if hoist:
        x_proj = matmul(seq, w_in, dtype)                      # [..., T, 4H]
        c, h = _lstm_update(bias + x_proj[..., 0, :], None)
        for t in range(1, seq.shape[-2]):
            c, h = _lstm_update((matmul(h, w_h, dtype) + bias) + x_proj[..., t, :], c)
        return h
    h = c = jnp.zeros(seq.shape[:-2] + w_h.shape[:1], jnp.float32)
    for t in range(seq.shape[-2]):             # K is 4 (or 10): unrolled, no scan overhead
        gates = (matmul(h, w_h, dtype) + bias) + matmul(seq[..., t, :], w_in, dtype)
        c, h = _lstm_update(gates, c)
    return h


# ====================================================================== parameters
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


def _dense(features: int, width: int, name: str, **kwargs):
    """(kernel, bias) of a Dense layer from `width` inputs (flax's names and initialisers:
    lecun-normal kernel, zero bias)."""
    return DenseParams(features, name=name, **kwargs)(jax.ShapeDtypeStruct((width,), jnp.float32))


class MLP(nn.Module):
    """`mlp_forward` with its parameters: `layers` Dense layers named dense_0, dense_1, ..."""
    hidden: int
    layers: int
    out: int
    activation: str = "elu"

    @nn.compact
    def __call__(self, x):
        widths = [x.shape[-1]] + [self.hidden] * (self.layers - 1)
        outs = [self.hidden] * (self.layers - 1) + [self.out]
        layers = [_dense(o, w, f"dense_{i}") for i, (w, o) in enumerate(zip(widths, outs))]
        return mlp_forward(layers, x, self.activation)


class GaussianHead(nn.Module):
    """`gaussian_head` with its parameters: an ELU MLP named "mlp" -> (mean, log_std)."""
    hidden: int
    layers: int
    out: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, x):
        y = MLP(self.hidden, self.layers, 2 * self.out, "elu", name="mlp")(x)
        return mean_log_std(y, self.log_std_min, self.log_std_max)


class LSTMCellParams(nn.Module):
    """The parameter dict of flax's OptimizedLSTMCell for inputs of `width`: dense i{gate}
    on the input (no bias), h{gate} on the hidden state (with the bias), the recurrent
    kernels drawn by `orthogonal_per_key` (flax's values); computes nothing."""
    hidden: int

    @nn.compact
    def __call__(self, width: int) -> dict:
        p = {}
        for g in LSTM_GATES:
            p[f"i{g}"] = {"kernel": _dense(self.hidden, width, f"i{g}", use_bias=False)[0]}
            kernel, bias = _dense(self.hidden, self.hidden, f"h{g}",
                                  kernel_init=orthogonal_per_key)
            p[f"h{g}"] = {"kernel": kernel, "bias": bias}
        return p


class LSTMEncoder(nn.Module):
    """`lstm_last_hidden` (flax's cell step by step) with its cell's parameters, "cell"."""
    hidden: int

    @nn.compact
    def __call__(self, seq):
        cell = LSTMCellParams(self.hidden, name="cell")(seq.shape[-1])
        return lstm_last_hidden(cell, seq, hoist=False)


# ====================================================================== distributions
def normal(mean, log_std) -> distrax.MultivariateNormalDiag:
    return distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))


def kl_tanh_gaussians(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """KL(tanh N_p || tanh N_q) = KL(N_p || N_q): KL is invariant under the bijection tanh."""
    return normal(mean_p, log_std_p).kl_divergence(normal(mean_q, log_std_q))


def gaussian_log_prob(x, mean, log_std) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis."""
    return normal(mean, log_std).log_prob(x)


# ====================================================================== target networks
def ema_update(target, online, tau, due=True):
    """target <- tau * target + (1 - tau) * online where `due` (a bool, traced ok), else
    target unchanged; `tau` is the fraction of the target kept (rolf's soft_copy_network,
    which SkiMo's model and DCSL's EMA target encoder both blend with)."""
    return jax.tree.map(lambda t, o: jnp.where(due, tau * t + (1.0 - tau) * o, t),
                        target, online)
