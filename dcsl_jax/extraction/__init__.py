"""Offline skill extraction: one folder per method (dcsl/), the runner Stage, SkillSet."""
