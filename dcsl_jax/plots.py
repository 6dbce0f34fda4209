"""Plots written into a run directory (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def scale_health_axis(ax) -> None:
    """A health panel's y axis: log where its positive values span more than a factor of
    10 (Q growing over decades), else linear from 0, so that a flat line (a fixed alpha)
    is drawn flat instead of its float rounding as a cliff on a log axis."""
    ys = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax.get_lines()]
                        or [np.zeros(0)])
    ys = ys[np.isfinite(ys)]
    positive = ys[ys > 0]
    if positive.size and positive.size == ys.size and positive.max() > 10 * positive.min():
        ax.set_yscale("log")
    else:
        ax.set_ylim(1.2 * ys.min(initial=0.0), 1.2 * max(1e-12, ys.max(initial=0.0)))


def plot_skill_lengths(lengths: np.ndarray, cfg, path: Path) -> None:
    """Histogram of the relabeled skill lengths H over valid starts (cf. the paper's Fig. 8)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    bins = np.arange(cfg.relabel.delta_min - 0.5, cfg.relabel.delta_max + 1.5)
    ax.hist(lengths, bins=bins, color="tab:blue", edgecolor="white")
    ax.axvline(cfg.relabel.init_length, color="tab:red", ls="--", lw=1, label=f"initial H={cfg.relabel.init_length}")
    ax.set_xlabel("skill length H_t")
    ax.set_ylabel("starts")
    mean = float(np.mean(lengths)) if len(lengths) else float("nan")
    ax.set_title(f"{cfg.data.env}: relabeled skill lengths\n(mean {mean:.1f} over {len(lengths)} valid starts)",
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
    fig.suptitle(f"{cfg.data.env}: DCSL skill extraction", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _series(rows: list[dict], key: str) -> np.ndarray:
    return np.array([float(r.get(key, np.nan)) for r in rows])


SEED_LINES_MAX = 16    # seeds drawn one by one beside the mean; more: the band alone


def eval_series(rows: list[dict], key: str) -> tuple:
    """(mean, low, high, per_seed) of evaluation `key` over the rows: the band is mean ±
    std, cut to [0, 1] for success (a rate); per_seed holds each seed's curve (columns
    `eval_<key>/s<k>`) where there are 2 to SEED_LINES_MAX seeds, else is empty. Why the
    seeds: on sparse tasks seeds either learn or never reach the goal, and mean ± std of
    such a split draws a band no seed is in."""
    mean = _series(rows, f"eval_{key}")
    std = np.nan_to_num(_series(rows, f"eval_{key}_std"))
    low, high = mean - std, mean + std
    if key == "success":
        low, high = np.clip(low, 0.0, 1.0), np.clip(high, 0.0, 1.0)
    cols = [k for k in (rows[0] if rows else {}) if k.startswith(f"eval_{key}/s")]
    per_seed = ([_series(rows, k) for k in sorted(cols, key=lambda c: int(c.rsplit("s", 1)[1]))]
                if 2 <= len(cols) <= SEED_LINES_MAX else [])
    return mean, low, high, per_seed


def plot_learning_curves(rows: list[dict], refs: dict, dcfg, path: Path,
                         bound: float | None = None) -> None:
    """Evaluation success / timesteps / return against episodes: mean ± std over seeds
    and each seed's own curve (eval_series), with the prior-drawn and random-skill references on the same evaluation episodes;
    below, the learner's health where the rows carry it: Q (mean and the largest |Q|,
    with the task's value `bound`), the temperature alpha and KL(pi || p), each on a log
    axis where it spans decades (scale_health_axis)."""
    plt = _pyplot()
    health = bool(rows) and "q" in rows[0]
    fig, grid = plt.subplots(2 if health else 1, 3, figsize=(13, 7.0 if health else 3.6),
                             dpi=110, squeeze=False)
    x = _series(rows, "episode") if rows else np.zeros(0)
    mark = "." if len(x) < 30 else None
    for ax, key in zip(grid[0], ("success", "timesteps", "return")):
        mean, low, high, per_seed = eval_series(rows, key)
        for i, seed in enumerate(per_seed):
            ax.plot(x, seed, color="tab:blue", lw=0.6, alpha=0.4,
                    label="each seed" if i == 0 else None)
        ax.plot(x, mean, marker=mark, color="tab:blue", label=f"{dcfg.agent} (mean)")
        ax.fill_between(x, low, high, color="tab:blue", alpha=0.2)
        for (name, ref), color in zip(refs.items(), ("tab:green", "tab:gray")):
            ax.axhline(ref[key], color=color, ls="--", lw=1, label=f"{name} skills")
        ax.set_title(f"eval {key}", fontsize=9)
    grid[0][0].legend(fontsize=7, loc="best")
    if health:
        ax = grid[1][0]
        ax.plot(x, np.abs(_series(rows, "q")), marker=mark, label="|mean Q|")
        seed_cols = [k for k in rows[0] if k.startswith("q_abs_max/s")]
        top = (np.max([_series(rows, k) for k in seed_cols], axis=0) if seed_cols
               else _series(rows, "q_abs_max"))
        ax.plot(x, top, marker=mark, label="max |Q| (largest seed)")
        if bound is not None and np.isfinite(bound):
            ax.axhline(bound, color="tab:red", ls="--", lw=1, label="value bound")
        scale_health_axis(ax)
        ax.set_title("critic", fontsize=9)
        ax.legend(fontsize=7, loc="best")
        for ax, key, title in ((grid[1][1], "alpha", "temperature alpha"),
                               (grid[1][2], "prior_divergence", "KL(pi || prior), nats")):
            y = _series(rows, key)
            ax.plot(x, y, marker=mark)
            scale_health_axis(ax)
            ax.set_title(title, fontsize=9)
    for ax in grid.ravel():
        ax.set_xlabel("episodes", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{dcfg.task}: {dcfg.agent} in skill space, {dcfg.seeds} seed(s), "
                 f"{dcfg.num_eval} fixed eval episodes", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_skill_durations(hist: np.ndarray, reasons, dcfg, path: Path) -> None:
    """The training skills' durations, stacked by why each ended (target reached, step
    cap, episode end): `hist` [reasons, max_steps + 1] counts summed over seeds."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    hist = np.asarray(hist, float)
    steps, bottom = np.arange(hist.shape[1]), np.zeros(hist.shape[1])
    total = max(hist.sum(), 1.0)
    for counts, name in zip(hist, reasons):
        ax.bar(steps, counts, bottom=bottom, width=0.9,
               label=f"{name} ({counts.sum() / total:.0%})")
        bottom += counts
    ax.set_xlabel("skill duration (low-level steps)", fontsize=8)
    ax.set_ylabel("skills", fontsize=8)
    ax.legend(fontsize=7, title="ended by", title_fontsize=7)
    ax.set_title(f"{dcfg.task}: {int(total)} training skills, {dcfg.agent}, "
                 f"{dcfg.seeds} seed(s)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_length_history(records: list[dict], cfg, path: Path) -> None:
    """The relabels of a run (relabels.jsonl records, relabel_log.to_record): the length
    histogram after each relabel (fraction of valid starts per H, one line per relabel,
    later = lighter), the median f(s_t, z_t, s_{t+alpha}) against alpha on the probe
    (relabel cuts at the first alpha with f <= eps), and mean H / fractions at delta_max
    and delta_min against the step."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), dpi=110)
    if not records:
        for ax in axes:
            ax.text(0.5, 0.5, "no relabel in this run", ha="center", va="center")
            ax.set_axis_off()
    else:
        colors = plt.cm.viridis(np.linspace(0.0, 0.9, len(records)))
        ax = axes[0]
        for rec, color in zip(records, colors):
            count = np.asarray(rec["hist"]["count"], float)
            ax.plot(rec["hist"]["H"], count / max(count.sum(), 1.0), color=color, marker=".",
                    label=f"step {rec['step']}")
        ax.axvline(cfg.relabel.init_length, color="tab:red", ls="--", lw=1, label=f"initial H={cfg.relabel.init_length}")
        ax.set_xlabel("skill length H_t")
        ax.set_ylabel("fraction of valid starts")
        ax.set_title("length histogram after each relabel", fontsize=9)
        ax.legend(fontsize=7, ncol=2)
        ax = axes[1]
        for rec, color in zip(records, colors):
            prof = rec["f_profile"]
            q50 = np.array([np.nan if v is None else v for v in prof["q50"]], float)
            ax.plot(prof["alpha"], q50, color=color, label=f"step {rec['step']}")
        last = records[-1]["f_profile"]
        lo = np.array([np.nan if v is None else v for v in last["q25"]], float)
        hi = np.array([np.nan if v is None else v for v in last["q75"]], float)
        ax.fill_between(last["alpha"], lo, hi, color=colors[-1], alpha=0.2, label="25-75 % (last)")
        ax.axhline(cfg.relabel.eps, color="k", lw=1, label=f"eps = {cfg.relabel.eps:g}")
        ax.axvline(cfg.relabel.delta_max, color="tab:red", ls=":", lw=1, label="delta_max")
        ax.set_xscale("log")
        ax.set_xlabel("alpha (steps after s_t)")
        ax.set_ylabel("logit f(s_t, z_t, s_t+alpha)")
        ax.set_title("median f on the probe (z_t from the lengths before the relabel)", fontsize=9)
        ax.legend(fontsize=7)
        ax = axes[2]
        steps = [r["step"] for r in records]
        ax.plot(steps, [r["lengths"]["H_mean"] for r in records], marker="o", label="mean H")
        ax.plot(steps, [r["lengths"]["H_p50"] for r in records], marker=".", label="median H")
        ax.set_ylim(cfg.relabel.delta_min - 1, cfg.relabel.delta_max + 1)
        ax.set_xlabel("step")
        ax.set_ylabel("H")
        twin = ax.twinx()
        twin.plot(steps, [r["lengths"]["frac_at_max"] for r in records], color="tab:red",
                  ls="--", marker="^", label="frac at delta_max")
        twin.plot(steps, [r["lengths"]["frac_at_min"] for r in records], color="tab:purple",
                  ls="--", marker="v", label="frac at delta_min")
        twin.set_ylim(0, 1)
        twin.set_ylabel("fraction of valid starts")
        ax.legend(loc="upper left", fontsize=7)
        twin.legend(loc="upper right", fontsize=7)
        ax.set_title("lengths over relabels", fontsize=9)
    fig.suptitle(f"{cfg.data.env}: skill lengths at every relabel", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def trajectory_view(env: str) -> str:
    """How lengths_along_trajectories draws an env: "maze" (the (x, y) path, obs dims 0, 1),
    "manipulation" (H_t against time with Meta-World's gripper / hand and object height,
    obs dims 3 / 2, 6) or "time" (H_t against time)."""
    if env.startswith(("pointmaze", "antmaze")):
        return "maze"
    if env.startswith(("pickplace", "peginsert")):
        return "manipulation"
    return "time"


# Meta-World's observation: [hand xyz, gripper opening, obj xyz, obj quat, ...]
_MANIPULATION_DIMS = {"gripper opening (3)": 3, "hand z (2)": 2, "object z (6)": 6}


def trajectory_episodes(episode_end: np.ndarray, count: int = 4) -> list[tuple[int, int]]:
    """(first, last) index of `count` episodes spread over the dataset (at 20 %..95 % of
    the episode list: for Meta-World RP that is from noisy to near-expert episodes)."""
    ends = np.unique(np.asarray(episode_end))
    firsts = np.concatenate([[0], ends[:-1] + 1])
    picks = np.unique(np.round(np.linspace(0.2, 0.95, count) * (len(ends) - 1)).astype(int))
    return [(int(firsts[i]), int(ends[i])) for i in picks]


def plot_lengths_along_trajectories(observations: np.ndarray, episode_end: np.ndarray,
                                    lengths: np.ndarray, valid: np.ndarray, cfg,
                                    path: Path) -> None:
    """Relabeled H_t along a few episodes (trajectory_episodes): for mazes the (x, y) path
    coloured by H_t; for Meta-World H_t against time with the gripper opening, hand and
    object height (grasp / transport / release phases); otherwise H_t against time.
    Starts that cannot hold a skill (episode end) are grey."""
    plt = _pyplot()
    view = trajectory_view(cfg.data.env)
    episodes = trajectory_episodes(episode_end)
    cols = 2
    rows = -(-len(episodes) // cols)
    size = (11, 4.8 * rows) if view == "maze" else (13, 3.2 * rows)
    fig, axes = plt.subplots(rows, cols, figsize=size, dpi=110, squeeze=False)
    norm = plt.Normalize(cfg.relabel.delta_min, cfg.relabel.delta_max)
    for ax, (first, last) in zip(axes.flat, episodes):
        t = np.arange(first, last + 1)
        h, ok = lengths[t].astype(float), valid[t]
        if view == "maze":
            xy = observations[t][:, :2]
            ax.plot(xy[:, 0], xy[:, 1], color="0.8", lw=0.8, zorder=1)
            ax.scatter(xy[~ok, 0], xy[~ok, 1], s=4, color="0.6", zorder=2)
            sc = ax.scatter(xy[ok, 0], xy[ok, 1], c=h[ok], cmap="viridis", norm=norm, s=6,
                            zorder=3)
            ax.scatter(xy[:1, 0], xy[:1, 1], marker="*", s=80, color="tab:red", zorder=4,
                       label="episode start")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (obs 0)", fontsize=8)
            ax.set_ylabel("y (obs 1)", fontsize=8)
            ax.legend(fontsize=7, loc="best")
            fig.colorbar(sc, ax=ax, label="H_t", shrink=0.8)
        else:
            steps = t - first
            ax.step(steps, np.where(ok, h, np.nan), where="post", color="tab:blue", lw=1.2,
                    label="H_t")
            ax.set_ylim(cfg.relabel.delta_min - 1, cfg.relabel.delta_max + 1)
            ax.set_ylabel("H_t", color="tab:blue", fontsize=8)
            ax.set_xlabel("step in episode", fontsize=8)
            if view == "manipulation":
                twin = ax.twinx()
                for (name, dim), color in zip(_MANIPULATION_DIMS.items(),
                                              ("tab:orange", "tab:gray", "tab:green")):
                    if dim < observations.shape[1]:
                        twin.plot(steps, observations[t, dim], color=color, lw=0.9, label=name)
                twin.set_ylabel("obs value", fontsize=8)
                twin.legend(fontsize=7, loc="upper right")
        ax.set_title(f"episode steps {first}..{last}", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(episodes):]:
        ax.set_axis_off()
    fig.suptitle(f"{cfg.data.env}: relabeled skill lengths along trajectories", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
