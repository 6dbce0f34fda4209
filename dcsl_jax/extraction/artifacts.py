"""An extraction run's summary and files: summary.txt / .json, the length histogram,
training curves, relabel history and lengths along trajectories, for a single run and for
every seed of a sweep (the same writer on that seed's slice)."""
from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from dcsl_jax.data.dataset import valid_starts
from dcsl_jax.extraction.dcsl.train import lengths_summary
from dcsl_jax.plots import (plot_length_history, plot_lengths_along_trajectories,
                            plot_skill_lengths, plot_training_curves)
from dcsl_jax.runner import write_atomic, write_csv
from dcsl_jax.stats import spread


def finish_one(cfg, state, dataset, rows, run_dir, first_chunk_s, sweep=None,
                relabels=(), provenance=None) -> dict:
    """One seed's summary, and with run_dir its artifacts (and, for seed k of a sweep,
    `sweep=(sweep run_dir, k)`: its config.json, metrics.csv and summary.json, which the
    runner writes for a single run; its summary.json holds `provenance`, the member's
    block, which the runner adds for a single run)."""
    summary = _summarize(cfg, state, dataset, rows, first_chunk_s, run_dir)
    if sweep is not None:
        summary["sweep"] = {"run_dir": str(sweep[0]) if sweep[0] else None, "index": sweep[1]}
    if run_dir:
        if sweep is not None:
            write_atomic(run_dir / "config.json", cfg.to_json())
            write_csv(run_dir / "metrics.csv", rows)
            written = {**summary, "provenance": provenance} if provenance else summary
            write_atomic(run_dir / "summary.json", json.dumps(written, indent=2))
        _write_artifacts(run_dir, cfg, state, dataset, rows, summary, relabels)
    return summary


def sweep_summary(cfg, per_seed: list, num_devices: int, run_dir) -> dict:
    """The sweep's summary: every number of the per-seed summaries as mean / sample std /
    per-seed list (stats.spread)."""
    first = per_seed[0]
    return {"env": cfg.data.env, "seeds": len(per_seed),
            "seed_list": [cfg.train.seed + k for k in range(len(per_seed))],
            "devices": num_devices, "steps": first["steps"],
            "dataset_size": first["dataset_size"],
            "final": {k: spread([s["final"][k] for s in per_seed]) for k in first["final"]},
            "lengths": {k: spread([s["lengths"][k] for s in per_seed])
                        for k in first["lengths"]},
            "steps_per_s": first["steps_per_s"],
            "seed_steps_per_s": len(per_seed) * first["steps_per_s"],
            "first_chunk_s": first["first_chunk_s"], "device": first["device"],
            "run_dir": str(run_dir) if run_dir else None,
            "seed_dirs": [s["run_dir"] for s in per_seed] if run_dir else None}


def _summarize(cfg, state, dataset, rows, compile_s, run_dir) -> dict:
    stats = {k: float(v) for k, v in
             jax.device_get(lengths_summary(state.lengths, dataset, cfg)).items()}
    last = rows[-1] if rows else {}
    timed = [float(r["steps_per_s"]) for r in rows[1:]] or [float(last.get("steps_per_s", 0))]
    return {"env": cfg.data.env, "steps": int(state.step), "dataset_size": int(dataset.size),
            "final": {k: float(last[k]) for k in ("loss_total", "loss_embedding",
                      "loss_contrastive", "loss_target", "bc_nll", "nce",
                      "contrastive_acc") if k in last},
            "lengths": stats, "steps_per_s": float(np.median(timed)) if timed else 0.0,
            "first_chunk_s": compile_s, "device": str(jax.devices()[0]),
            "run_dir": str(run_dir) if run_dir else None}


def _write_artifacts(run_dir: Path, cfg, state, dataset, rows, summary, relabels) -> None:
    lengths = np.asarray(state.lengths)
    valid = np.asarray(valid_starts(dataset, state.lengths))
    np.save(run_dir / "skill_lengths.npy", lengths)
    plot_skill_lengths(lengths[valid], cfg, run_dir / "skill_lengths.png")
    plot_training_curves(rows, cfg, run_dir / "training_curves.png")
    plot_length_history(relabels, cfg, run_dir / "skill_lengths_history.png")
    plot_lengths_along_trajectories(np.asarray(dataset.observations),
                                    np.asarray(dataset.episode_end), lengths, valid, cfg,
                                    run_dir / "lengths_along_trajectories.png")
    (run_dir / "summary.txt").write_text(format_summary(summary) + "\n")


def format_summary(summary: dict) -> str:
    if "seeds" in summary:
        return _format_sweep(summary)
    if "variants" in summary:
        return "\n".join([f"DCSL variants sharing one program — {summary['env']}, "
                          f"{len(summary['variants'])} members, run directory "
                          f"{summary['run_dir']}"]
                         + [f"[{name}]\n{format_summary(one)}"
                            for name, one in summary["variants"].items()])
    L = summary["lengths"]
    lines = [f"DCSL skill extraction — {summary['env']}  ({summary['device']})",
             f"  steps {summary['steps']}, dataset {summary['dataset_size']} transitions, "
             f"{summary['steps_per_s']:.0f} steps/s (first chunk incl. compile "
             f"{(summary['first_chunk_s'] or 0):.1f} s)",
             "  final losses: " + ", ".join(f"{k} {v:.4f}" for k, v in summary["final"].items()),
             f"  skill length H over {int(L['valid_starts'])} valid starts: mean {L['H_mean']:.2f}, "
             f"p5 {L['H_p5']:.0f}, median {L['H_p50']:.0f}, p95 {L['H_p95']:.0f}, "
             f"range [{L['H_min']:.0f}, {L['H_max']:.0f}]"]
    sweep = summary.get("sweep")
    if summary.get("run_dir") and sweep:
        lines.append(f"  run directory: {summary['run_dir']} (position {sweep['index']} in the "
                     f"sweep {sweep['run_dir']}, whose checkpoints/ hold every member)")
    elif summary.get("run_dir"):
        lines.append(f"  run directory: {summary['run_dir']} (config.json, metrics.csv, "
                     "checkpoints/, skill_lengths.png, training_curves.png, summary.txt)")
    return "\n".join(lines)


def _format_sweep(summary: dict) -> str:
    pm = lambda d, f=".4f": f"{d['mean']:{f}} ± {d['std']:{f}}"
    L, seeds = summary["lengths"], summary["seed_list"]
    lines = [f"DCSL skill extraction — {summary['env']}, {summary['seeds']} seeds "
             f"{seeds[0]}..{seeds[-1]} on {summary['devices']} device(s)  ({summary['device']})",
             f"  steps {summary['steps']} per seed, dataset {summary['dataset_size']} "
             f"transitions, {summary['seed_steps_per_s']:.0f} seed-steps/s "
             f"({summary['steps_per_s']:.0f} steps/s; first chunk incl. compile "
             f"{(summary['first_chunk_s'] or 0):.1f} s)",
             "  final losses (mean ± std over seeds): "
             + ", ".join(f"{k} {pm(v)}" for k, v in summary["final"].items()),
             f"  skill length H: mean {pm(L['H_mean'], '.2f')}, median "
             f"{pm(L['H_p50'], '.1f')}, per seed {[round(v, 2) for v in L['H_mean']['per_seed']]}"]
    if summary.get("run_dir"):
        lines.append(f"  run directory: {summary['run_dir']} (config.json, metrics.csv with "
                     "per-seed columns <key>/s<k>, checkpoints/ with the seed axis, summary.txt; "
                     f"seed_<s>/ per seed: {', '.join(Path(d).name for d in summary['seed_dirs'])})")
    return "\n".join(lines)
