"""Downstream agents over the skill space: the skill replay buffer and skill-prior SAC."""
