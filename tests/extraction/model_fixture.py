"""The skill model's saved values (`model_fixture.npz`): for each skill / state encoder, the
parameter tree from one key, every method's output on fixed inputs and the gradient of
their sum. The file was written by `python -m tests.extraction.model_fixture --write`
from the Flax modules that first defined the model; rewrite it only when the model is
meant to change (tests/extraction/test_model.py compares against it)."""
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.extraction.dcsl.model import apply, encoder_input_shape, init_params
from tests.extraction.method_configs import method_config

FIXTURE = Path(__file__).with_name("model_fixture.npz")
# small enough for a fixture of a few tens of kB, every depth as the presets have it
SIZES = {"model.hidden": 8, "model.rep_hidden": 4, "model.rep_dim": 4, "model.state_latent": 4, "model.skill_dim": 2}
# name -> (method row, overrides): every skill encoder, both state encoders
CONFIGS = {"dcsl": ("dcsl", {}),
           "mlp": ("dcsl", {"model.skill_encoder": "mlp", "model.state_encoder": "mlp"}),
           "spirl": ("spirl", {}),
           "skimo": ("skimo", {}),
           "bc": ("bc", {})}
METHODS = ("skill_encoder", "skill_decoder", "skill_prior", "skill_state_rep", "state_rep",
           "state_encoder", "obs_decoder", "target_predictor", "similarity", "target_heads",
           "contrastive_reps")
BATCH = 3


def fixture_config(name):
    method, overrides = CONFIGS[name]
    return method_config(method, **SIZES, **overrides)


def fixture_inputs(cfg, seed=0) -> dict:
    """Every method's arguments, leading axes as the callers have them (the decoder over a
    window, E over a stack of states)."""
    rng = np.random.default_rng(seed)
    normal = lambda *shape: rng.normal(size=shape).astype(np.float32)
    b, d, z_dim, h_dim = BATCH, cfg.data.obs_dim, cfg.model.skill_dim, cfg.model.state_latent
    obs, nxt, h = normal(b, d), normal(b, d), normal(b, h_dim)
    z = np.tanh(normal(b, z_dim))
    return {"skill_encoder": (normal(b, *encoder_input_shape(cfg)),),
            "skill_decoder": (normal(b, 2, d), np.tanh(normal(b, 2, z_dim))),
            "skill_prior": (obs,), "skill_state_rep": (obs, z), "state_rep": (nxt,),
            "state_encoder": (normal(2, b, d),), "obs_decoder": (h,),
            "target_predictor": (h, z), "similarity": (obs, z, nxt),
            "target_heads": (h, z), "contrastive_reps": (obs, z, nxt)}


def method_calls(cfg, inputs) -> dict:
    """The methods the config has (BC has no skill encoder) with their arguments."""
    return {m: inputs[m] for m in METHODS
            if not (m == "skill_encoder" and cfg.model.skill_encoder == "none")}


def outputs_and_grads(cfg, params, inputs):
    """(every method's output, the gradient of the sum of all outputs w.r.t. params)."""
    calls = method_calls(cfg, inputs)
    outputs = lambda p: {m: apply(cfg, p, m, *args) for m, args in calls.items()}
    total = lambda p: sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(outputs(p)))
    return jax.jit(lambda p: (outputs(p), jax.grad(total)(p)))(params)


def flat(tree, prefix) -> dict:
    """{prefix/key/path: array} of a pytree of arrays."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {prefix + jax.tree_util.keystr(path): np.asarray(x) for path, x in leaves}


def init(name) -> dict:
    """The fixture's parameter tree of config `name` (key 0)."""
    return init_params(jax.random.PRNGKey(0), fixture_config(name))


def entries(name, params, at=None) -> dict:
    """The fixture's arrays of config `name`: `params` under name/params/..., the outputs
    and the gradient at `at` (default: `params`) under name/outputs/..., name/grads/..."""
    cfg = fixture_config(name)
    out, grads = outputs_and_grads(cfg, params if at is None else at, fixture_inputs(cfg))
    return {**flat(params, f"{name}/params"), **flat(out, f"{name}/outputs"),
            **flat(grads, f"{name}/grads")}


def pack(entries: dict) -> dict:
    """One float32 vector and a JSON index of (key, shape): a small file."""
    index = json.dumps([(k, list(v.shape)) for k, v in entries.items()])
    values = np.concatenate([v.astype(np.float32).ravel() for v in entries.values()])
    return {"index": np.array(index), "values": values}


def unpack(packed) -> dict:
    entries, offset = {}, 0
    for key, shape in json.loads(str(packed["index"])):
        size = int(np.prod(shape))
        entries[key] = packed["values"][offset: offset + size].reshape(shape)
        offset += size
    return entries


def saved() -> dict:
    with np.load(FIXTURE) as f:
        return unpack(f)


def write_fixture():
    arrays = {}
    for name in CONFIGS:
        arrays.update(entries(name, init(name)))
    assert all(v.dtype == np.float32 for v in arrays.values())
    np.savez_compressed(FIXTURE, **pack(arrays))
    print(f"{FIXTURE}: {len(arrays)} arrays, {FIXTURE.stat().st_size} bytes")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.extraction.model_fixture --write")
    write_fixture()
