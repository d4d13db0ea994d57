"""Simulated studies cached on disk, keyed by their spec and the code that simulates them.

    from analysis.cache import cached_trials
    trials = cached_trials(preset("paper-training", participants=14), cache="/tmp/studies")

Model selection, rule tuning and the shift suite simulate the same studies again and again;
a study folder under `cache` (never inside the repository: the caller names it) is reused
while its spec and the simulation's source code are unchanged (the key hashes both, so a
change of the world makes a new study, never a stale one). Without a cache the study is
simulated in memory.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from analysis.datasets import LabelledTrial, labelled_trial, load_folder
from analysis.study import StudySpec, simulate_study, write_study
from controller.sim.material import PRESETS

_CODE_DIRS = ("controller",)
_CODE_FILES = ("analysis/study.py", "controller/data/conditions.json")


def code_digest(spec: StudySpec) -> str:
    """SHA-256 of the simulation's source (the controller package, its condition library and
    analysis/study.py) and of the files the spec names: a material file, the tuned rules (with
    the rules in the loop), a model file."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    files = [p for d in _CODE_DIRS for p in sorted((root / d).rglob("*.py"))]
    files += [root / f for f in _CODE_FILES]
    for p in files:
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    named = [] if spec.material in PRESETS else [Path(spec.material)]
    if spec.labels == "rules":
        named.append(root / "controller" / "data" / "rules.json")
    elif spec.labels != "oracle":
        named.append(Path(spec.labels))
    for p in named:
        h.update(p.read_bytes() + b"\0")
    return h.hexdigest()


def study_key(spec: StudySpec) -> str:
    """A short name for the study folder: the spec's name and seed, and a hash of spec and code."""
    body = json.dumps(asdict(spec), sort_keys=True, default=str) + code_digest(spec)
    digest = hashlib.sha256(body.encode()).hexdigest()[:16]
    return f"{spec.name}-s{spec.seed}-{digest}"


def cached_trials(
    spec: StudySpec,
    cache: str | Path | None = None,
    *,
    jobs: int = 0,
    progress: Callable[[int, int], None] | None = None,
    whole_trial: bool = False,
) -> list[LabelledTrial]:
    """The study's labelled trials: from `cache` if simulated there before, else simulated
    (and written there when `cache` is given)."""
    if cache is not None:
        folder = Path(cache) / study_key(spec)
        if not (folder / "study.json").is_file():
            write_study(simulate_study(spec, jobs=jobs, progress=progress), folder)
        return load_folder(folder, whole_trial=whole_trial)
    result = simulate_study(spec, jobs=jobs, progress=progress)
    return [
        labelled_trial(
            run.records,
            key=f"trials/{t.file_name}",
            participant=t.participant,
            condition=t.condition,
            rate_hz=spec.rate_hz,
            whole_trial=whole_trial,
        )
        for t, run in zip(result.plan.trials, result.runs, strict=True)
    ]
