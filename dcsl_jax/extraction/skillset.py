"""The frozen skills of a finished extraction, as one pytree the downstream agents use.

`SkillSet` holds the extraction's parameters and answers what skill execution needs (paper
section 4.3, appendix B.2): the prior p(z | s), the closed-loop decoder's action, the
predicted target state O(T(E(s0), z)) and whether it is reached. How a method executes
its skills -- the limit on a skill's steps (max_skill_steps), fixed-length or target-ended, the termination
dims and threshold -- is data (`Execution`), so skill sets of several methods stack into
one population (`stack`) that a row's program vmaps over. The agents reach the skills
only through it. Built from an extraction run directory (`SkillSet.load`, Orbax, no
dataset needed) or from a TrainState in memory (`SkillSet.from_state`). Each reading the
paper leaves open is in the method that makes it.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcsl_jax.config import Config
from dcsl_jax.data.normalize import ObsNorm, denormalize, normalize
from dcsl_jax.extraction.dcsl.model import apply


class Execution(struct.PyTreeNode):
    """How a method's skills execute, as data (scalars, or [members] in a stack):
    `max_skill_steps` i32 the most low-level steps a skill runs (delta_max; H for
    fixed-length skills), `target_ended` bool whether a skill ends where its predicted
    target is reached (DCSL) or only at max_skill_steps (SPiRL, SkiMo, BC), `termination_mask` f32 [D] 1 on
    the termination dims, `threshold` f32 the distance on them that counts as reached."""
    max_skill_steps: jax.Array
    target_ended: jax.Array
    termination_mask: jax.Array
    threshold: jax.Array

    @classmethod
    def of(cls, cfg: Config, max_skill_steps: Optional[int] = None) -> "Execution":
        """The execution rule a Config names (`max_skill_steps`: another limit than its
        own)."""
        mask = np.zeros(cfg.data.obs_dim, np.float32)
        mask[list(cfg.data.termination_dims)] = 1.0
        own = cfg.relabel.init_length if cfg.relabel.execution == "fixed" else cfg.relabel.delta_max
        return cls(max_skill_steps=jnp.int32(own if max_skill_steps is None else max_skill_steps),
                   target_ended=jnp.asarray(cfg.relabel.execution != "fixed"),
                   termination_mask=jnp.asarray(mask),
                   threshold=jnp.float32(cfg.data.termination_threshold))


# the networks skill execution and the agents read (the rest -- q, phi, psi -- stay
# with the extraction run)
DOWNSTREAM_NETS = ("skill_prior_head", "skill_decoder_head", "state_encoder_cell",
                   "state_encoder_mlp", "obs_decoder_mlp", "target_predictor_mlp")
TARGET_NETS = ("state_encoder_cell", "state_encoder_mlp", "obs_decoder_mlp",
               "target_predictor_mlp")


class SkillSet(struct.PyTreeNode):
    """The extraction's params, its Config (static) and the decoder mode. `obs_shift` /
    `obs_scale` (None = identity) map raw states to the model's inputs: the extraction's
    dataset mean / floored std when it ran with cfg.data.obs_norm (data/normalize.py; the
    TrainState's `obs_norm`, saved in the checkpoint as {"mean", "std"}), else None.
    `execution` (None: the one cfg names) is how the skills run; `max_skill_steps_bound` (static,
    None: the execution's own) the largest max_skill_steps of a stack, which sizes the duration
    histograms."""
    params: dict
    obs_shift: Optional[jax.Array] = None
    obs_scale: Optional[jax.Array] = None
    execution: Optional[Execution] = None
    cfg: Config = struct.field(pytree_node=False, default=None)
    decoder: str = struct.field(pytree_node=False, default="mean")
    max_skill_steps_bound: Optional[int] = struct.field(pytree_node=False, default=None)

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
        leading seed axis) needs `seed=` (one of the sweep's seeds, cfg.train.seed ..
        cfg.train.seed + n - 1), or is named by one seed's folder `<run>/seed_<s>`; a single
        run takes `seed=` only as its own seed. A variants run (`extract(variants=...)`:
        config.json has "variants") is named by one member's folder `<run>/<name>`."""
        from dcsl_jax import checkpoint as ckpt   # here: importing Orbax costs ~2 s
        run_dir = Path(run_dir)
        config_file = run_dir / "config.json"
        if not config_file.exists():
            raise FileNotFoundError(f"{run_dir}: not an extraction run (no config.json)")
        raw = json.loads(config_file.read_text())
        cfg = Config.from_json(config_file.read_text())
        if "variants" in raw:
            raise ValueError(f"{run_dir} holds {len(raw['variants'])} variants: load one "
                             f"member's folder, {run_dir}/<{'|'.join(variant_names(raw))}>")
        parent = member_of(run_dir)    # <run>/seed_<s> of a sweep, <run>/<name> of variants
        if parent is not None:
            if seed is not None and seed != cfg.train.seed:
                raise ValueError(f"{run_dir} holds seed {cfg.train.seed}, not seed {seed}")
            if "seeds" in parent:
                return cls.load(run_dir.parent, step, decoder, seed=cfg.train.seed)
            index = variant_names(parent).index(run_dir.name)
            saved = ckpt.load_tree(run_dir.parent / "checkpoints", step)
            return cls._from_saved(jax.tree_util.tree_map(lambda x: np.asarray(x)[index],
                                                          saved), cfg, decoder)
        seeds = raw.get("seeds", 1)
        first = cfg.train.seed
        if seeds > 1 and seed is None:
            raise ValueError(f"{run_dir} is a sweep of {seeds} seeds ({first}..{first + seeds - 1}): "
                             f"pass seed=<s> or load {run_dir}/seed_<s>")
        if seed is not None and not first <= seed < first + seeds:
            raise ValueError(f"{run_dir} holds seed(s) {first}..{first + seeds - 1}, not {seed}")
        saved = ckpt.load_tree(run_dir / "checkpoints", step)
        if seeds > 1:   # every leaf of a sweep's state has the seed axis first
            saved = jax.tree_util.tree_map(lambda x: np.asarray(x)[seed - first], saved)
            cfg = cfg.replace(train=dict(seed=seed))
        return cls._from_saved(saved, cfg, decoder)

    @classmethod
    def _from_saved(cls, saved: dict, cfg: Config, decoder: str) -> "SkillSet":
        """From one member's checkpointed train state (its params and obs_norm)."""
        params = jax.tree_util.tree_map(jnp.asarray, saved["params"])
        norm = saved.get("obs_norm")
        shift, scale = (None, None) if not norm else (jnp.asarray(norm["mean"]),
                                                      jnp.asarray(norm["std"]))
        return cls(params=params, obs_shift=shift, obs_scale=scale, cfg=cfg,
                   decoder=_check_decoder(decoder, cfg))

    def save(self, run_dir, step: int, summary: Optional[dict] = None) -> Path:
        """Write the skills alone as a run directory `SkillSet.load` reads: config.json,
        one Orbax checkpoint at `step` holding only the networks downstream reads
        (DOWNSTREAM_NETS) and the normalisation -- a few MB where the extraction's
        checkpoints also hold the optimizer state and the dataset-sized lengths -- and
        `summary` (the extraction's) as summary.json. Refuses a folder that holds files."""
        from dcsl_jax import checkpoint as ckpt   # here: importing Orbax costs ~2 s
        run_dir = Path(run_dir)
        if run_dir.exists() and any(run_dir.iterdir()):
            raise FileExistsError(f"{run_dir}: not empty; the skills go into a new folder")
        run_dir.mkdir(parents=True, exist_ok=True)
        view = self.downstream_view()
        norm = None if self.obs_shift is None else {"mean": self.obs_shift,
                                                    "std": self.obs_scale}
        (run_dir / "config.json").write_text(self.cfg.to_json())
        mngr = ckpt.manager(run_dir / "checkpoints", keep=1, async_save=False)
        try:
            ckpt.save(mngr, step, {"params": view.params, "obs_norm": norm},
                      self.cfg.to_json())
            mngr.wait_until_finished()
        finally:
            mngr.close()
        if summary is not None:
            (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        return run_dir

    # ---- sizes
    @property
    def obs_dim(self) -> int:
        return self.cfg.data.obs_dim

    @property
    def skill_dim(self) -> int:
        return self.cfg.model.skill_dim

    # ---- execution
    @property
    def rule(self) -> Execution:
        """The execution data: `execution`, or the rule cfg names."""
        return self.execution if self.execution is not None else Execution.of(self.cfg)

    @property
    def max_skill_steps(self) -> int:
        """The most low-level steps any skill of this set runs (static): delta_max (the
        paper: "a certain number of timesteps"); for fixed-length skills
        (cfg.relabel.execution="fixed": SPiRL, SkiMo, BC) their length H = init_length, which
        `reached` never cuts short; a stack's largest."""
        if self.max_skill_steps_bound is not None:
            return self.max_skill_steps_bound
        return self.cfg.relabel.init_length if self.cfg.relabel.execution == "fixed" else self.cfg.relabel.delta_max

    def with_max_skill_steps(self, steps: int) -> "SkillSet":
        """The same skills limited to `steps` low-level steps (every member of a stack)."""
        rule = self.rule
        return self.replace(execution=rule.replace(
            max_skill_steps=jnp.full_like(rule.max_skill_steps, steps)),
            max_skill_steps_bound=int(steps))

    # ---- observation layout
    def observe(self, env_obs: jax.Array) -> jax.Array:
        """The skills' view of an env observation: its first obs_dim dims (the preset's
        obs_slice: pick-place keeps 18 of metaworld's 39 dims, kitchen 30), the layout
        they were trained on."""
        return env_obs[..., : self.cfg.data.obs_dim]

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
        return self.model_prior(self._in(obs))

    def model_prior(self, model_obs):
        """p(z | s) of states already on the model's input scale (`normalize`d)."""
        return apply(self.cfg, self.params, "skill_prior", model_obs)

    @property
    def prior_head(self) -> dict:
        """The prior head's parameters (SAC's pi starts as their copy)."""
        return self.params["params"]["skill_prior_head"]

    def latent_params(self) -> dict:
        """E's and T's parameters in the model's layout: what a latent skill model
        fine-tunes and `encode` / `dynamics` take."""
        nets = self.params["params"]
        keep = [k for k in ("state_encoder_cell", "state_encoder_mlp", "target_predictor_mlp")
                if k in nets]
        return {"params": {k: nets[k] for k in keep}}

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

    def skill_target(self, obs, z):
        """The target execution tracks: `target` for target-ended skills, zeros for
        fixed-length ones (they have none), so every member of a stack carries the same
        values as its own skill set would."""
        s_hat = self.target(obs, z)
        return jnp.where(self.rule.target_ended, s_hat, jnp.zeros_like(s_hat))

    def distance(self, s_hat, obs):
        """||s_hat - s||_2 over the termination dims (the execution's mask)."""
        diff = (s_hat - obs) * self.rule.termination_mask
        return jnp.sqrt(jnp.sum(diff * diff, axis=-1))

    def reached(self, s_hat, obs):
        """Whether the skill's predicted target state is reached (appendix C.1):
        ||s_hat[dims] - s[dims]||_2 < threshold on the preset's termination dims
        (antmaze 11 named dims / 0.5, kitchen obs[:18] / 0.1, pick-place hand xyz +
        gripper / 0.02; tasks.py). Fixed-length skills (target_ended False) never reach
        a target: they end at max_skill_steps, or with the episode."""
        rule = self.rule
        return rule.target_ended & (self.distance(s_hat, obs) < rule.threshold)

    def downstream_view(self) -> "SkillSet":
        """The same skills with only the networks execution and the agents read
        (DOWNSTREAM_NETS) and the execution as data: what a population stacks."""
        nets = {k: v for k, v in self.params["params"].items() if k in DOWNSTREAM_NETS}
        return self.replace(params={"params": nets}, execution=self.rule,
                            max_skill_steps_bound=self.max_skill_steps)


# Config fields a stack's members must share: the networks downstream reads are built
# from them (the prior, the decoder, SAC's pi as the prior's copy), and the inputs' view
# and scale. The termination dims and threshold are execution data: they may differ.
STACK_FIELDS = ("data.obs_dim", "data.action_dim", "model.skill_dim", "model.hidden",
                "model.mlp_layers", "model.log_std_min", "model.log_std_max", "model.fused_lstm",
                "model.fused_heads", "train.matmul_dtype", "data.obs_norm", "data.obs_slice")


def stack(members: Sequence[SkillSet], latent: bool = False) -> SkillSet:
    """Skill sets of one task (several methods, or copies for several seeds) as one, every
    leaf with a leading member axis: what a population's `vmap` takes, member k's skills
    as `tree_map(lambda x: x[k], stacked)`.

    The members must agree on STACK_FIELDS (else ValueError naming the field). The
    stack's static Config is that of its first target-ended member (else the first
    member's); a fixed-length member never evaluates its target networks
    (`skill_target`), so it carries the zeros of that Config's instead, whatever its own
    E's architecture (SkiMo's MLP beside DCSL's LSTM cell). With `latent` (an agent that
    fine-tunes E and T: CEM) every member keeps its own, and members whose E or T differ
    in architecture are refused. `max_skill_steps_bound` is the largest limit. Stacking copies of one
    skill set changes nothing of what it computes."""
    views = [m.downstream_view() for m in members]
    first = views[0]
    field = lambda cfg, path: cfg.leaves()[path.split(".")[1]]
    for m in views[1:]:
        for f in STACK_FIELDS:
            if field(m.cfg, f) != field(first.cfg, f):
                raise ValueError(f"skill sets differ in {f} ({field(first.cfg, f)} vs "
                                 f"{field(m.cfg, f)}): a stack holds one task's skills")
        if m.decoder != first.decoder or (m.obs_shift is None) != (first.obs_shift is None):
            raise ValueError("skill sets differ in their decoder mode or normalisation")
        if (m.cfg.model.skill_encoder == "none") != (first.cfg.model.skill_encoder == "none"):
            raise ValueError("a flat policy (BC: the decoder ignores z) does not stack with "
                             "skills")
    ended = [m for m in views if bool(m.rule.target_ended)]
    template = (ended or views)[0]
    own = template.params["params"]

    if latent:
        for m in views[1:]:
            for f in ("state_encoder", "state_latent"):
                mine, theirs = getattr(first.cfg.model, f), getattr(m.cfg.model, f)
                if theirs != mine:
                    raise ValueError(f"skill sets differ in model.{f} ({mine} vs "
                                     f"{theirs}): an agent that fine-tunes E and T "
                                     "runs them in populations of their own")

    def aligned(m):
        nets = dict(m.params["params"])
        if not latent and not bool(m.rule.target_ended):
            for k in TARGET_NETS:
                nets.pop(k, None)
            nets.update({k: jax.tree_util.tree_map(jnp.zeros_like, own[k])
                         for k in TARGET_NETS if k in own})
        return m.replace(params={"params": nets}, cfg=template.cfg, max_skill_steps_bound=None)

    bound = max(m.max_skill_steps for m in views)
    out = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[aligned(m) for m in views])
    return out.replace(max_skill_steps_bound=bound)


def encode(cfg: Config, latent_params: dict, model_obs):
    """h = E(s) with E's parameters `latent_params` (`SkillSet.latent_params`, or a
    fine-tuned copy) under the extraction's Config `cfg`; s on the model's input scale."""
    return apply(cfg, latent_params, "state_encoder", model_obs)


def dynamics(cfg: Config, latent_params: dict, h, z):
    """h' = T(h, z): the target predictor as skill dynamics, with `latent_params`."""
    return apply(cfg, latent_params, "target_predictor", h, z)


def member(stacked: SkillSet, k: int) -> SkillSet:
    """Member k of a stack (its leaves' k-th entries)."""
    return jax.tree_util.tree_map(lambda x: x[k], stacked)


def member_of(run_dir: Path) -> Optional[dict]:
    """The config.json (as a dict) of the seed sweep or variants run whose member folder
    `run_dir` is (`<run>/seed_<s>`, `<run>/<name>`: no checkpoints of its own, its
    parent's config.json has "seeds" or "variants"), else None."""
    parent = run_dir.parent / "config.json"
    if (run_dir / "checkpoints").exists() or not (run_dir.parent / "checkpoints").exists() \
            or not parent.exists():
        return None
    raw = json.loads(parent.read_text())
    return raw if "seeds" in raw or "variants" in raw else None


def variant_names(raw: dict) -> list:
    """A variants run's member names, in member order (its config.json as a dict)."""
    return [v["name"] for v in raw["variants"]]


def _check_decoder(decoder: str, cfg: Config) -> str:
    """With cfg.loss.bc_loss="mse" the decoder's log-std gets no gradient (only its mean is
    trained), so `decoder="sample"` is refused for such skills."""
    if decoder not in ("mean", "sample"):
        raise ValueError(f"decoder must be 'mean' or 'sample', got {decoder!r}")
    if decoder == "sample" and cfg.loss.bc_loss == "mse":
        raise ValueError("decoder='sample' needs a trained decoder std; these skills were "
                         "extracted with bc_loss='mse' (only the mean is trained): use "
                         "decoder='mean'")
    return decoder


__all__ = ["SkillSet", "Execution", "stack", "member", "member_of", "variant_names", "encode", "dynamics",
           "DOWNSTREAM_NETS", "STACK_FIELDS"]
