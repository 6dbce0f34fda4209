"""DCSL (Choi & Seo, ICLR 2025): the skill model, its losses, relabeling and training."""
