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


def plot_learning_curves(rows: list[dict], refs: dict, dcfg, path: Path) -> None:
    """Evaluation success / timesteps / return against episodes: mean ± std over seeds,
    with the prior-drawn and random-skill references on the same evaluation episodes."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=110)
    x = np.array([float(r["episode"]) for r in rows]) if rows else np.zeros(0)
    for ax, key in zip(axes, ("success", "timesteps", "return")):
        mean = np.array([float(r[f"eval_{key}"]) for r in rows]) if rows else np.zeros(0)
        std = np.array([float(r.get(f"eval_{key}_std", 0.0)) for r in rows]) if rows else mean
        ax.plot(x, mean, marker="." if len(x) < 30 else None, label=f"{dcfg.agent} (mean)")
        ax.fill_between(x, mean - std, mean + std, alpha=0.25)
        for (name, ref), color in zip(refs.items(), ("tab:green", "tab:gray")):
            ax.axhline(ref[key], color=color, ls="--", lw=1, label=f"{name} skills")
        ax.set_xlabel("episodes", fontsize=8)
        ax.set_title(f"eval {key}", fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{dcfg.task}: {dcfg.agent} in skill space, {dcfg.seeds} seed(s), "
                 f"{dcfg.num_eval} fixed eval episodes", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
