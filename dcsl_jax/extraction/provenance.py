"""Which skills a downstream run uses, and the record it keeps of them.

An extraction run is finished when its newest checkpoint is the step its config.json
asks for and its summary.json is written. `load_skills` takes the final checkpoint of a
finished run; an unfinished run's only when asked: `step=N` (that checkpoint) or
`allow_partial` (the newest). `skills_record` is what downstream writes under
"extraction" in its config.json: the run, the step, the method, the seed, a fingerprint
of the skills' Config and one of the networks downstream reads (the same for the run and
for its skills exported by SkillSet.save). A resume compares `record_identity` (all of it but where the run lies).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple, Optional

from dcsl_jax.config import GROUP_OF, Config
from dcsl_jax.data.provenance import fingerprint, json_fingerprint
from dcsl_jax.extraction.skillset import SkillSet, member_of, variant_names
from dcsl_jax.runner import RunDirError


class Extraction(NamedTuple):
    """An extraction run folder as downstream sees it."""
    root: Path               # the folder with config.json and checkpoints/ (a sweep's)
    seed: Optional[int]      # a sweep member's seed (the run named its seed_<s>/), else None
    cfg: Config              # the root's Config (steps: what it asks for)
    steps: list              # the checkpointed steps, ascending
    finished: bool
    member: Optional[Path] = None   # a sweep's or variants run's member folder (`run`)


def read_extraction(run) -> Extraction:
    """The run folder `run` (a single run, `<sweep>/seed_<s>` or `<variants>/<name>`), read
    without loading anything: its config, checkpointed steps and whether it finished."""
    from dcsl_jax import checkpoint as ckpt   # here: importing Orbax costs ~2 s
    run = Path(run)
    if not (run / "config.json").exists():
        raise FileNotFoundError(f"{run}: not an extraction run (no config.json)")
    root, seed, member = run, None, None
    if member_of(run) is not None:
        root, member = run.parent, run
        seed = Config.from_json((run / "config.json").read_text()).train.seed
    raw = json.loads((root / "config.json").read_text())
    if raw.get("seeds", 1) > 1 and seed is None:
        raise ValueError(f"{run} is a sweep of {raw['seeds']} seeds: name one seed's folder, "
                         f"{run}/seed_<s>")
    if "variants" in raw and member is None:
        raise ValueError(f"{run} holds {len(raw['variants'])} variants: name one member's "
                         f"folder, {run}/<{'|'.join(variant_names(raw))}>")
    cfg = Config.from_json(json.dumps(raw))
    steps = ckpt.saved_steps(root / "checkpoints")
    finished = bool(steps) and steps[-1] == cfg.train.steps and (root / "summary.json").exists()
    return Extraction(root, seed, cfg, steps, finished, member)


def load_skills(run, step: Optional[int] = None, allow_partial: bool = False):
    """(SkillSet, record) of the extraction run `run`: its final checkpoint when it
    finished, else checkpoint `step` or (allow_partial) its newest; an unfinished run
    without either, a missing step or a checkpoint that does not read is a ValueError."""
    from dcsl_jax import checkpoint as ckpt
    ex = read_extraction(run)
    saved = ", ".join(map(str, ex.steps)) or "none"
    if step is not None and step not in ex.steps:
        raise ValueError(f"{run}: no checkpoint at step {step} (saved: {saved})")
    if step is None and not ex.steps:
        raise ValueError(f"{run}: the extraction saved no checkpoint yet")
    if step is None and not (ex.finished or allow_partial):
        missing = "" if (ex.root / "summary.json").exists() else ", no summary.json"
        raise ValueError(f"{run}: the extraction is unfinished (newest checkpoint: step "
                         f"{ex.steps[-1]} of {ex.cfg.train.steps}{missing}); finish it with "
                         "extract --resume, or pass --extract-step N (saved: "
                         f"{saved}) or --allow-partial to use it as it is")
    step = ex.steps[-1] if step is None else step
    with ckpt.quiet():
        try:
            skills, failure = SkillSet.load(ex.member or ex.root, step=step, seed=ex.seed), None
        except Exception as err:    # a damaged checkpoint: Orbax raises bare Exception
            failure = ckpt.read_failure(err)
    if failure:
        raise ValueError(f"{ex.root / 'checkpoints' / str(step)} cannot be read ({failure})")
    return skills, skills_record(skills, run, step)


def skills_record(skills: SkillSet, run=None, step: Optional[int] = None) -> dict:
    """The record of `skills`: taken from the extraction run `run` at `step`, or handed
    over in memory (run None). The config fingerprint is of the skills' Config (a sweep
    member's own seed; the dataset is in the run's own config.json)."""
    return {"run": str(Path(run).resolve()) if run is not None else None, "step": step,
            "method": skills.cfg.method, "seed": skills.cfg.train.seed, "decoder": skills.decoder,
            "config_fingerprint": config_fingerprint(skills.cfg),
            "params_fingerprint": skills_fingerprint(skills)}


def config_fingerprint(cfg: Config) -> str:
    """The fingerprint of a Config: of its flat form (`Config.flat_json`, {leaf field:
    value}), so it is the same for a config before and after the fields were grouped,
    and skills archives made then are still told to be the same config."""
    return json_fingerprint(json.loads(cfg.flat_json()))


def skills_fingerprint(skills: SkillSet) -> str:
    """A fingerprint of what downstream reads of the skills: the networks it runs
    (SkillSet.downstream_view, as SkillSet.save exports them) and the normalisation."""
    return fingerprint({"params": skills.downstream_view().params,
                        "obs_shift": skills.obs_shift, "obs_scale": skills.obs_scale})


def recorded_dataset(run) -> Optional[str]:
    """The fingerprint of the dataset the extraction run `run` trained on, as it recorded
    it: its config.json's (a sweep or variants member's: its run's), else its
    summary.json's provenance (the skills alone, SkillSet.save, keep that); None where
    neither records one (a run from before these records, or no run: skills in memory)."""
    if run is None:
        return None
    run = Path(run)
    read = lambda path: json.loads(path.read_text()) if path.exists() else {}
    configs = [run / "config.json"] + ([run.parent / "config.json"] if member_of(run) else [])
    for path in configs:
        found = (read(path).get("dataset") or {}).get("fingerprint")
        if found:
            return found
    return (read(run / "summary.json").get("provenance") or {}).get("dataset_fingerprint")


def record_identity(record: Optional[dict]) -> Optional[dict]:
    """What a resume compares of a skills record (or of a population's {method: record}):
    everything but where the run lies."""
    if record is None:
        return None
    if "params_fingerprint" not in record:
        return {name: record_identity(one) for name, one in record.items()}
    return {k: v for k, v in record.items() if k != "run"}


def check_reusable(run, cfg: Config, dataset_path=None) -> None:
    """A finished extraction in `run` (downstream's own `<run>/extract`) is reused only
    when it has the settings asked for now, and the dataset file named (or the
    generated data when none is): else RunDirError saying what differs."""
    text = (Path(run) / "config.json").read_text()
    saved, now = Config.from_json(text).leaves(), cfg.leaves()
    differs = sorted(f"{GROUP_OF[k]}.{k}" if k in GROUP_OF else k
                     for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    data = json.loads(text).get("dataset") or {}
    want = str(Path(dataset_path).resolve()) if dataset_path is not None else None
    if data and (data.get("path") != want if want else data.get("source") != "generated"):
        differs.append("dataset")
    if differs:
        raise RunDirError(f"{run}: holds a finished extraction that differs in "
                          f"{', '.join(differs)} from the one asked for; choose another "
                          "--run directory, or ask for the same extraction")


__all__ = ["Extraction", "read_extraction", "load_skills", "skills_record",
           "config_fingerprint", "skills_fingerprint", "recorded_dataset", "record_identity", "check_reusable"]
