"""TEMPORARY stand-in (the sacmath branch brings the real buffer)."""
import jax
import jax.numpy as jnp
from flax import struct


class SkillTransition(struct.PyTreeNode):
    obs: jax.Array
    z: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    duration: jax.Array
