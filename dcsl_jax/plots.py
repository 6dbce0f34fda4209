"""Plots written into a run directory (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_skill_lengths(lengths: np.ndarray, cfg, path: Path) -> None:
    """Histogram of the relabeled skill lengths H over valid starts (cf. the paper's Fig. 8)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    bins = np.arange(cfg.delta_min - 0.5, cfg.delta_max + 1.5)
    ax.hist(lengths, bins=bins, color="tab:blue", edgecolor="white")
    ax.axvline(cfg.init_length, color="tab:red", ls="--", lw=1, label=f"initial H={cfg.init_length}")
    ax.set_xlabel("skill length H_t")
    ax.set_ylabel("starts")
    mean = float(np.mean(lengths)) if len(lengths) else float("nan")
    ax.set_title(f"{cfg.env}: relabeled skill lengths\n(mean {mean:.1f} over {len(lengths)} valid starts)",
                 fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


CURVES = (("loss_total", "L_total"), ("bc_nll", "BC -log pi"),
          ("kl_skill_prior", "KL(sg(q) || p(z|s))"), ("nce", "contrastive NCE"),
          ("loss_target", "L_target"), ("contrastive_acc", "contrastive top-1 acc"),
          ("grad_norm", "grad norm"), ("H_mean", "mean H (valid starts)"))


def plot_training_curves(rows: list[dict], cfg, path: Path) -> None:
    """Loss terms and mean skill length against training step."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.5), dpi=110)
    steps = np.array([float(r["step"]) for r in rows]) if rows else np.zeros(0)
    for ax, (key, title) in zip(axes.flat, CURVES):
        values = np.array([float(r.get(key, np.nan)) for r in rows]) if rows else np.zeros(0)
        ax.plot(steps, values, marker="." if len(steps) < 30 else None)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{cfg.env}: DCSL skill extraction", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
