"""The frozen skills of a finished extraction, as one pytree the downstream agents use.

`SkillSet` holds the extraction's parameters and answers what skill execution needs (paper
section 4.3, appendix B.2): the prior p(z | s), the closed-loop decoder's action, the
predicted target state O(T(E(s0), z)) and whether it is reached. Built from an extraction
run directory (`SkillSet.load`, Orbax, no dataset needed) or from a TrainState in memory
(`SkillSet.from_state`). Each reading the paper leaves open is in the method that makes it.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcsl_jax.config import Config
from dcsl_jax.data.normalize import ObsNorm, denormalize, normalize
from dcsl_jax.extraction.dcsl.model import apply


class SkillSet(struct.PyTreeNode):
    """The extraction's params, its Config (static) and the decoder mode. `obs_shift` /
    `obs_scale` (None = identity) map raw states to the model's inputs: the extraction's
    dataset mean / floored std when it ran with cfg.obs_norm (data/normalize.py; the
    TrainState's `obs_norm`, saved in the checkpoint as {"mean", "std"}), else None."""
    params: dict
    obs_shift: Optional[jax.Array] = None
    obs_scale: Optional[jax.Array] = None
    cfg: Config = struct.field(pytree_node=False, default=None)
    decoder: str = struct.field(pytree_node=False, default="mean")

    # ---- construction
    @classmethod
    def from_state(cls, cfg: Config, state, decoder: str = "mean") -> "SkillSet":
        """From an extraction TrainState (or anything with `.params`)."""
        norm = getattr(state, "obs_norm", None)
        shift, scale = (None, None) if norm is None else (norm.mean, norm.std)
        return cls(params=state.params, obs_shift=shift, obs_scale=scale, cfg=cfg,
                   decoder=_check_decoder(decoder, cfg))

    @classmethod
    def load(cls, run_dir, step: Optional[int] = None, decoder: str = "mean",
             seed: Optional[int] = None) -> "SkillSet":
        """From an extraction run directory (its config.json and latest checkpoint).

        A seed sweep (`extract --seeds n`: config.json has "seeds", the checkpoint a
        leading seed axis) needs `seed=` (one of the sweep's seeds, cfg.seed ..
        cfg.seed + n - 1), or is named by one seed's folder `<run>/seed_<s>`; a single
        run takes `seed=` only as its own seed."""
        from dcsl_jax import checkpoint as ckpt   # here: importing Orbax costs ~2 s
        run_dir = Path(run_dir)
        config_file = run_dir / "config.json"
        if not config_file.exists():
            raise FileNotFoundError(f"{run_dir}: not an extraction run (no config.json)")
        raw = json.loads(config_file.read_text())
        cfg = Config.from_json(config_file.read_text())
        if not (run_dir / "checkpoints").exists() and (run_dir.parent / "checkpoints").exists() \
                and "seeds" in json.loads((run_dir.parent / "config.json").read_text()):
            if seed is not None and seed != cfg.seed:   # <run>/seed_<s>: seed s of the sweep
                raise ValueError(f"{run_dir} holds seed {cfg.seed}, not seed {seed}")
            return cls.load(run_dir.parent, step, decoder, seed=cfg.seed)
        seeds = raw.get("seeds", 1)
        first = cfg.seed
        if seeds > 1 and seed is None:
            raise ValueError(f"{run_dir} is a sweep of {seeds} seeds ({first}..{first + seeds - 1}): "
                             f"pass seed=<s> or load {run_dir}/seed_<s>")
        if seed is not None and not first <= seed < first + seeds:
            raise ValueError(f"{run_dir} holds seed(s) {first}..{first + seeds - 1}, not {seed}")
        saved = ckpt.load_tree(run_dir / "checkpoints", step)
        if seeds > 1:   # every leaf of a sweep's state has the seed axis first
            saved = jax.tree_util.tree_map(lambda x: np.asarray(x)[seed - first], saved)
            cfg = dataclasses.replace(cfg, seed=seed)
        params = jax.tree_util.tree_map(jnp.asarray, saved["params"])
        norm = saved.get("obs_norm")
        shift, scale = (None, None) if not norm else (jnp.asarray(norm["mean"]),
                                                      jnp.asarray(norm["std"]))
        return cls(params=params, obs_shift=shift, obs_scale=scale, cfg=cfg,
                   decoder=_check_decoder(decoder, cfg))

    # ---- sizes
    @property
    def obs_dim(self) -> int:
        return self.cfg.obs_dim

    @property
    def skill_dim(self) -> int:
        return self.cfg.skill_dim

    @property
    def max_skill_steps(self) -> int:
        """Default cap on a skill's low-level steps: delta_max (the paper: "a certain
        number of timesteps"); for fixed-length skills (cfg.execution="fixed": SPiRL,
        SkiMo, BC) their length H = init_length, which `reached` never cuts short."""
        return self.cfg.init_length if self.cfg.execution == "fixed" else self.cfg.delta_max

    # ---- observation layout
    def observe(self, env_obs: jax.Array) -> jax.Array:
        """The skills' view of an env observation: its first obs_dim dims (the preset's
        obs_slice: pick-place keeps 18 of metaworld's 39 dims, kitchen 30), the layout
        they were trained on."""
        return env_obs[..., : self.cfg.obs_dim]

    @property
    def obs_norm(self) -> Optional[ObsNorm]:
        """The extraction's normalisation (None: the model saw raw states)."""
        if self.obs_shift is None:
            return None
        return ObsNorm(mean=self.obs_shift, std=self.obs_scale)

    def _in(self, obs):
        return normalize(obs, self.obs_norm)

    def _out(self, model_obs):
        return denormalize(model_obs, self.obs_norm)

    # ---- the frozen networks (all broadcast over leading axes)
    def prior(self, obs):
        """p(z | s): pre-tanh (mean, log_std)."""
        return apply(self.cfg, self.params, "skill_prior", self._in(obs))

    def act(self, obs, z, rng: Optional[jax.Array] = None):
        """pi(a | s, z): the decoder's MEAN action (deterministic closed-loop execution, as
        SPiRL's and SkiMo's executed skills); `decoder="sample"` draws from its Gaussian
        (with `rng`). Actions are clipped to the env's [-1, 1] box."""
        mean, log_std = apply(self.cfg, self.params, "skill_decoder",
                              self._in(obs), z)
        if self.decoder == "sample":
            mean = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
        return jnp.clip(mean, -1.0, 1.0)

    def target(self, obs, z):
        """s_hat = O(T(E(s0), z)) in raw observation units: O's output is mapped back
        through the extraction's normalisation, so the termination threshold stays in the
        units the paper states."""
        h = apply(self.cfg, self.params, "state_encoder", self._in(obs))
        h_next = apply(self.cfg, self.params, "target_predictor", h, z)
        return self._out(apply(self.cfg, self.params, "obs_decoder", h_next))

    def distance(self, s_hat, obs):
        dims = jnp.asarray(self.cfg.termination_dims)
        return jnp.linalg.norm(s_hat[..., dims] - obs[..., dims], axis=-1)

    def reached(self, s_hat, obs):
        """Whether the skill's predicted target state is reached (appendix C.1):
        ||s_hat[dims] - s[dims]||_2 < threshold on the preset's termination dims
        (antmaze 11 named dims / 0.5, kitchen obs[:18] / 0.1, pick-place hand xyz +
        gripper / 0.02; tasks.py). Fixed-length skills (cfg.execution="fixed") never reach
        a target: they end after max_skill_steps, or with the episode."""
        if self.cfg.execution == "fixed":
            return jnp.zeros(jnp.broadcast_shapes(s_hat.shape, obs.shape)[:-1], bool)
        return self.distance(s_hat, obs) < self.cfg.termination_threshold


def _check_decoder(decoder: str, cfg: Config) -> str:
    """With cfg.bc_loss="mse" the decoder's log-std gets no gradient (only its mean is
    trained), so `decoder="sample"` is refused for such skills."""
    if decoder not in ("mean", "sample"):
        raise ValueError(f"decoder must be 'mean' or 'sample', got {decoder!r}")
    if decoder == "sample" and cfg.bc_loss == "mse":
        raise ValueError("decoder='sample' needs a trained decoder std; these skills were "
                         "extracted with bc_loss='mse' (only the mean is trained): use "
                         "decoder='mean'")
    return decoder


__all__ = ["SkillSet"]
