"""Relabeled skill lengths under variants of the contrastive loss / relabel (issue #14).

    python experiments/length_study.py --task pointmaze-medium --steps 3000 \
        --set relabel.relabel_every=1000 --out runs/length_study/pointmaze \
        --variants "baseline:;epneg:loss.episode_negatives=16;eps5:relabel.eps=5.0"
    python experiments/length_study.py --task antmaze-large --steps 100000 \
        --out runs/length_study/antmaze --no-progress                 # GPU, paper budget

One extraction per variant (dcsl_jax.extraction.stage.extract, run dir <out>/<name>; a finished
one is reused, an unfinished one resumed), all on the same dataset (loaded once). A
variant is "name:key=value,key=value" (Config fields, values as Python literals; an empty
list is the task's preset); --set applies to every variant. Writes <out>/study.json and
<out>/study.md (per variant: the lengths after the last relabel -- mean, percentiles,
std, fractions at delta_max / delta_min --, f quantiles on the relabel probe for
positives and negatives, the first alpha with f <= eps, contrastive accuracy, final
losses, and whether the lengths follow the behaviour: `alignment`) and
<out>/length_study.png (histograms and f profiles of all variants); every run dir keeps
its own relabels.jsonl, skill_lengths_history.png and lengths_along_trajectories.png.
--eps-sweep (default the paper's -30,-5,0,5,30 and 2) also relabels each final state once more
with every eps of the grid, without training: where that eps would put the lengths
under the run's learned f.

Alignment (host NumPy, computed on the final lengths of the valid starts):
  * mazes: straightness of the next W = delta_max steps of the (x, y) path,
    |p_{t+W} - p_t| / sum |p_{i+1} - p_i| (1 = a straight line, about 0 = a U-turn), a
    property of the data that does not depend on H; reported as the Spearman
    correlation of H_t with it (> 0: longer skills on straight stretches) and the mean H
    on the most curved / the straightest quarter of the starts; and the steps to the
    next turn of the path (heading change > 45 deg between the 5 steps before and after,
    capped at delta_max): Spearman of H_t with it, mean H of the starts with a turn
    within 10 steps and of those with none within delta_max.
  * Meta-World (obs = hand xyz, gripper, object xyz, ...): the phase of the start from the
    state and the next steps: "grasp" (hand within 6 cm of the object, object on the
    table, gripper closing by > 0.1 within 10 steps), "release" (gripper opening by > 0.1
    within 10 steps with the object lifted), "transport" (object lifted > 2 cm above its
    episode's first height, hand within 6 cm of it, no release coming, object moving
    > 1 cm in the next 5 steps), "hold" (the same, object not moving), "reach" (hand
    > 6 cm from an object on the table), "other"; mean H per phase. metaworld's scripted
    pick-place policy never opens the gripper at the goal (it holds the object there),
    so "release" occurs only in the noisy / random segments.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()

# the CPU study's variants (docs/length_study.md) plus eps = 2 and dot with tau = 2, which
# it did not train (the eps sweep covers eps = 2 for one relabel)
DEFAULT_VARIANTS = ("baseline:;"
                    "epneg64:loss.episode_negatives=64;"
                    "epneg128:loss.episode_negatives=128;"
                    "eps2:relabel.eps=2.0;"
                    "epneg64_eps2:loss.episode_negatives=64,relabel.eps=2.0;"
                    "cos_t0.1:loss.similarity='cosine',loss.nce_temperature=0.1;"
                    "dot_t2:loss.nce_temperature=2.0")


# ---------------------------------------------------------------- alignment (NumPy)
def straightness(xy: np.ndarray, episode_end: np.ndarray, window: int):
    """[N] |p_{t+W} - p_t| / path length over t..t+W, NaN where t + W leaves the episode."""
    n = len(xy)
    t = np.arange(n)
    ok = t + window <= episode_end
    step = np.r_[np.linalg.norm(np.diff(xy, axis=0), axis=1), 0.0]
    cum = np.r_[0.0, np.cumsum(step)]
    end = np.minimum(t + window, n - 1)
    path = cum[end] - cum[t]
    chord = np.linalg.norm(xy[end] - xy[t], axis=1)
    return np.where(ok & (path > 1e-9), chord / np.maximum(path, 1e-9), np.nan)


def steps_to_next_turn(xy: np.ndarray, episode_end: np.ndarray, cap: int, lag: int = 5,
                       angle: float = 45.0) -> np.ndarray:
    """[N] steps from t to the next turn of the (x, y) path, at most `cap` (also where the
    episode ends first). A turn is a step u where the heading of p_u - p_{u-lag} and of
    p_{u+lag} - p_u differ by more than `angle` degrees (both moves longer than 1e-3)."""
    n = len(xy)
    u = np.arange(n)
    first = np.r_[0, np.unique(episode_end)[:-1] + 1][np.searchsorted(np.unique(episode_end),
                                                                      episode_end)]
    ok = (u - lag >= first) & (u + lag <= episode_end)
    d1 = xy[u] - xy[np.maximum(u - lag, 0)]
    d2 = xy[np.minimum(u + lag, n - 1)] - xy[u]
    n1, n2 = np.linalg.norm(d1, axis=1), np.linalg.norm(d2, axis=1)
    cos = np.sum(d1 * d2, 1) / np.maximum(n1 * n2, 1e-12)
    turn = ok & (n1 > 1e-3) & (n2 > 1e-3) & (cos < np.cos(np.radians(angle)))
    nxt = np.full(n + 1, n + cap + 1)                   # index of the next turn after t
    for t in range(n - 1, -1, -1):
        nxt[t] = t + 1 if turn[min(t + 1, n - 1)] and t + 1 < n else nxt[t + 1]
    return np.minimum(np.minimum(nxt[:n] - u, episode_end - u), cap)


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    if len(a) < 3 or ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def manipulation_phases(obs: np.ndarray, episode_end: np.ndarray, ahead: int = 10):
    """[N] phase names of the starts (see the module docstring)."""
    n = len(obs)
    t = np.arange(n)
    later = np.minimum(t + ahead, episode_end)
    grip, hand, objp = obs[:, 3], obs[:, 0:3], obs[:, 4:7]
    ends = np.unique(episode_end)
    firsts = np.r_[0, ends[:-1] + 1]
    rest_z = objp[firsts, 2][np.searchsorted(ends, episode_end)]
    near = np.linalg.norm(hand - objp, axis=1) < 0.06
    lifted = objp[:, 2] > rest_z + 0.02
    closing = grip[later] - grip < -0.1
    opening = grip[later] - grip > 0.1
    moving = np.linalg.norm(objp[np.minimum(t + 5, episode_end)] - objp, axis=1) > 0.01
    phase = np.full(n, "other", dtype=object)
    phase[~near & ~lifted] = "reach"
    phase[lifted & near & ~opening] = "hold"
    phase[lifted & near & ~opening & moving] = "transport"
    phase[near & ~lifted & closing] = "grasp"
    phase[lifted & opening] = "release"
    return phase


def alignment(cfg, observations: np.ndarray, episode_end: np.ndarray,
              lengths: np.ndarray, valid: np.ndarray) -> dict:
    from dcsl_jax.plots import trajectory_view
    view = trajectory_view(cfg.data.env)
    h = lengths.astype(float)
    if view == "maze":
        s = straightness(observations[:, :2], episode_end, cfg.relabel.delta_max)
        ok = valid & np.isfinite(s)
        if ok.sum() < 8:
            return {"kind": "maze", "starts": int(ok.sum())}
        lo, hi = np.quantile(s[ok], [0.25, 0.75])
        turn = steps_to_next_turn(observations[:, :2], episode_end, cfg.relabel.delta_max)
        soon, none = ok & (turn <= 10), ok & (turn >= cfg.relabel.delta_max)
        return {"kind": "maze", "starts": int(ok.sum()),
                "spearman_H_next_turn": _spearman(h[ok], turn[ok]),
                "H_mean_turn_within_10": float(h[soon].mean()) if soon.any() else float("nan"),
                "H_mean_no_turn": float(h[none].mean()) if none.any() else float("nan"),
                "starts_turn_within_10": int(soon.sum()), "starts_no_turn": int(none.sum()),
                # at delta_max although a turn comes within 10 steps (too long) / with no
                # turn within delta_max (as long as allowed): 0 and 1 for lengths that cut
                # at every turn
                "frac_at_max_turn_within_10": float(np.mean(h[soon] == cfg.relabel.delta_max))
                if soon.any() else float("nan"),
                "frac_at_max_no_turn": float(np.mean(h[none] == cfg.relabel.delta_max))
                if none.any() else float("nan"),
                "spearman_H_straightness": _spearman(h[ok], s[ok]),
                "H_mean_curved_q1": float(h[ok & (s <= lo)].mean()),
                "H_mean_straight_q4": float(h[ok & (s >= hi)].mean()),
                "straightness_q1_q4": [float(lo), float(hi)]}
    if view == "manipulation":
        phase = manipulation_phases(observations, episode_end)
        out = {"kind": "manipulation"}
        for name in ("reach", "grasp", "transport", "hold", "release", "other"):
            m = valid & (phase == name)
            out[f"H_mean_{name}"] = float(h[m].mean()) if m.any() else float("nan")
            out[f"starts_{name}"] = int(m.sum())
        return out
    return {"kind": "none"}


# ---------------------------------------------------------------- one variant
def eps_sweep(cfg, run_dir: Path, dataset, eps_values) -> dict:
    """One more relabel of the finished run's final state with each eps (no training):
    where the paper's eps grid would put the lengths under this run's f."""
    import dataclasses

    import jax
    from dcsl_jax.checkpoint import load_stage
    from dcsl_jax.data.dataset import valid_starts
    from dcsl_jax.extraction.dcsl.train import init_train_state
    from dcsl_jax.extraction.dcsl.relabel import length_stats, relabel
    state, _ = load_stage(run_dir / "checkpoints",
                          lambda: init_train_state(jax.random.PRNGKey(cfg.train.seed), cfg, dataset))
    out = {}
    for eps in eps_values:
        c = cfg.replace(relabel=dict(eps=float(eps)))
        new = relabel(state.params, dataset, state.lengths, c)
        stats = jax.device_get(length_stats(new, valid_starts(dataset, new), c))
        out[f"{eps:g}"] = {k: float(stats[k]) for k in ("H_mean", "H_p50", "frac_at_max",
                                                        "frac_at_min")}
    return out


def summarize_variant(name: str, overrides: dict, cfg, run_dir: Path, dataset,
                      eps_values=()) -> dict:
    from dcsl_jax.data.dataset import valid_starts
    from dcsl_jax.extraction.dcsl.relabel_log import read_relabel_log
    import jax.numpy as jnp

    summary = json.loads((run_dir / "summary.json").read_text())
    records = read_relabel_log(run_dir / "relabels.jsonl")
    lengths = np.load(run_dir / "skill_lengths.npy")
    valid = np.asarray(valid_starts(dataset, jnp.asarray(lengths)))
    h = lengths[valid].astype(float)
    out = {"name": name, "overrides": overrides, "run_dir": str(run_dir),
           "relabels": len(records), "final": summary["final"],
           "lengths": {**summary["lengths"], "H_std": float(h.std()),
                       "frac_at_max": float(np.mean(h == cfg.relabel.delta_max)),
                       "frac_at_min": float(np.mean(h == cfg.relabel.delta_min))},
           "alignment": alignment(cfg, np.asarray(dataset.observations),
                                  np.asarray(dataset.episode_end), lengths, valid),
           "steps_per_s": summary.get("steps_per_s")}
    if eps_values:
        out["eps_sweep"] = eps_sweep(cfg, run_dir, dataset, eps_values)
    if records:
        last = records[-1]
        out["last_relabel"] = {"step": last["step"], "hist": last["hist"], "f": last["f"],
                               "first_fail": last["first_fail"], "f_profile": last["f_profile"]}
    return out


def run_variant(name, overrides, args, common, dataset, log) -> dict:
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.stage import extract
    cfg = get_config(args.task, **{**common, **overrides})
    run_dir = args.out / name
    if not (run_dir / "summary.json").exists():
        t0 = time.perf_counter()
        log(f"[{name}] extraction: {cfg.train.steps} steps, {overrides or 'preset'} -> {run_dir}")
        extract(cfg, run_dir, dataset=dataset, resume=(run_dir / "config.json").exists(),
                progress=not args.no_progress)
        log(f"[{name}] done in {time.perf_counter() - t0:.0f} s")
    else:
        log(f"[{name}] finished earlier, reusing {run_dir}")
    return summarize_variant(name, overrides, cfg, run_dir, dataset, args.eps_sweep)


# ---------------------------------------------------------------- table + figure
def _fmt(v, digits=2):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def markdown(results: list[dict], header: dict) -> str:
    mid = 2   # index of the median in relabel.QUANTILES
    lines = [f"# Length study: {header['task']}, {header['steps']} steps",
             "", f"common settings: `{header['common']}`; device: {header['device']}", "",
             "| variant | overrides | H mean | p5 / p50 / p95 | H std | at δmax | at δmin | "
             "f pos s_b | f pos α<H | f neg episode | f neg random | first f≤ε (p50) | "
             "crosses | acc | nce | bc_nll | alignment |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        L, f = r["lengths"], r.get("last_relabel", {}).get("f", {})
        ff = r.get("last_relabel", {}).get("first_fail", {})
        med = lambda k: _fmt(f[k][mid]) if f.get(k) else "–"
        a = r["alignment"]
        if a.get("kind") == "maze" and "spearman_H_straightness" in a:
            al = (f"ρ(H, straight) {a['spearman_H_straightness']:+.2f}; H curved/straight "
                  f"{a['H_mean_curved_q1']:.1f}/{a['H_mean_straight_q4']:.1f}; "
                  f"ρ(H, next turn) {a['spearman_H_next_turn']:+.2f}; H turn≤10/none "
                  f"{a['H_mean_turn_within_10']:.1f}/{a['H_mean_no_turn']:.1f}; at δmax "
                  f"turn≤10/none {a['frac_at_max_turn_within_10']:.2f}/"
                  f"{a['frac_at_max_no_turn']:.2f}")
        elif a.get("kind") == "manipulation":
            al = " ".join(f"{k}:{_fmt(a[f'H_mean_{k}'], 1)}" for k in
                          ("reach", "grasp", "transport", "hold", "release"))
        else:
            al = "–"
        lines.append(
            f"| {r['name']} | `{r['overrides'] or 'preset'}` | {_fmt(L['H_mean'])} | "
            f"{_fmt(L['H_p5'], 0)} / {_fmt(L['H_p50'], 0)} / {_fmt(L['H_p95'], 0)} | "
            f"{_fmt(L['H_std'])} | {_fmt(L['frac_at_max'])} | {_fmt(L['frac_at_min'])} | "
            f"{med('pos_b')} | {med('pos_window')} | {med('neg_episode')} | "
            f"{med('neg_random')} | {_fmt(ff['alpha'][mid], 0) if ff else '–'} | "
            f"{_fmt(ff.get('frac')) if ff else '–'} | "
            f"{_fmt(r['final'].get('contrastive_acc'))} | {_fmt(r['final'].get('nce'), 3)} | "
            f"{_fmt(r['final'].get('bc_nll'), 3)} | {al} |")
    sweep = [r for r in results if r.get("eps_sweep")]
    if sweep:
        grid = list(sweep[0]["eps_sweep"])
        lines += ["", "One more relabel of each final state with the eps grid (no training; "
                  "mean H / fraction at δmax / at δmin):", "",
                  "| variant | " + " | ".join(f"ε = {e}" for e in grid) + " |",
                  "|---|" + "---|" * len(grid)]
        for r in sweep:
            cells = [f"{v['H_mean']:.1f} / {v['frac_at_max']:.2f} / {v['frac_at_min']:.2f}"
                     for v in r["eps_sweep"].values()]
            lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    lines += ["", "f quantiles are the NCE logit (f / τ) on the relabel probe at the last "
              "relabel (relabel.relabel_stats), medians shown; 'crosses' = fraction of probe "
              "starts with some α ≤ horizon where f ≤ ε inside their episode."]
    return "\n".join(lines) + "\n"


def plot_study(results: list[dict], header: dict, path: Path) -> None:
    from dcsl_jax.plots import _pyplot
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), dpi=110)
    for r in results:
        last = r.get("last_relabel")
        if not last:
            continue
        count = np.asarray(last["hist"]["count"], float)
        axes[0].plot(last["hist"]["H"], count / max(count.sum(), 1), marker=".", label=r["name"])
        q50 = np.array([np.nan if v is None else v for v in last["f_profile"]["q50"]], float)
        axes[1].plot(last["f_profile"]["alpha"], q50, label=r["name"])
    axes[0].set_xlabel("H_t")
    axes[0].set_ylabel("fraction of valid starts")
    axes[0].set_title("lengths after the last relabel", fontsize=9)
    axes[1].axhline(0.0, color="k", lw=0.8)
    axes[1].set_xscale("log")
    axes[1].set_xlabel("alpha")
    axes[1].set_ylabel("median logit f(s_t, z_t, s_t+alpha)")
    axes[1].set_title("f on the probe at the last relabel (each variant's own eps applies)",
                      fontsize=9)
    for ax in axes:
        ax.legend(fontsize=7)
    fig.suptitle(f"{header['task']}: {header['steps']} steps, {header['common']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    from dcsl_jax.overrides import parse_override, parse_variants
    from dcsl_jax.presets import get_config
    from dcsl_jax.data import load_dataset
    from dcsl_jax.data.provenance import dataset_fingerprint
    from dcsl_jax.provenance import code_version, provenance

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pointmaze-medium")
    p.add_argument("--steps", type=int, help="training steps per variant (preset: 100000)")
    p.add_argument("--variants", default=DEFAULT_VARIANTS)
    p.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                   help="Config override for every variant (e.g. relabel.relabel_every=1000)")
    p.add_argument("--out", type=Path, default=Path("runs/length_study"))
    p.add_argument("--dataset", type=Path, help="a D4RL / Minari file (default: generated)")
    p.add_argument("--data-dir", type=Path)
    p.add_argument("--eps-sweep", default="-30,-5,0,2,5,30",
                   type=lambda t: [float(x) for x in t.split(",") if x.strip()],
                   help="eps values of one extra relabel of each final state ('' = none); "
                        "write --eps-sweep=-5,0 (with '=') when the list starts with '-'")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    import jax
    code_version()       # the code as the study starts (read once per process)
    common = dict(args.set)
    if args.steps is not None:
        common["train.steps"] = args.steps
    variants = list(parse_variants(args.variants).items())
    base = get_config(args.task, **common)
    for name, overrides in variants:          # fail on a bad field before any run
        get_config(args.task, **{**common, **overrides})
    log = lambda msg: print(msg, flush=True)
    log(f"length study: {args.task}, {base.train.steps} steps, {len(variants)} variants "
        f"({', '.join(n for n, _ in variants)}), device {jax.devices()[0]}")
    dataset = load_dataset(args.dataset, base, data_dir=args.data_dir,
                           progress=not args.no_progress)
    data = dataset_fingerprint(dataset)
    args.out.mkdir(parents=True, exist_ok=True)
    header = {"task": args.task, "steps": base.train.steps, "common": common,
              "device": str(jax.devices()[0]), "dataset_size": int(dataset.size)}
    results = []
    for name, overrides in variants:
        results.append(run_variant(name, overrides, args, common, dataset, log))
        r = results[-1]
        log(f"[{name}] H mean {r['lengths']['H_mean']:.2f}, at δmax "
            f"{r['lengths']['frac_at_max']:.2f}, at δmin {r['lengths']['frac_at_min']:.2f}; "
            f"alignment {r['alignment']}")
        origin = provenance({"extract": {v["name"]: json.loads(
            (Path(v["run_dir"]) / "config.json").read_text()) for v in results}}, dataset=data)
        (args.out / "study.json").write_text(json.dumps(
            {"header": header, "variants": results, "provenance": origin}, indent=1))
    (args.out / "study.md").write_text(markdown(results, header))
    plot_study(results, header, args.out / "length_study.png")
    log(f"wrote {args.out / 'study.md'}, study.json, length_study.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
