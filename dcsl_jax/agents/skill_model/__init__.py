"""SkiMo's skill model: networks (and planning pieces), losses, training step."""
