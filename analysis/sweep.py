"""Parameter sweeps: a grid of simulated studies, each cell one or more independent draws.

    phrilab sweep sweep.toml --engine local --out sweeps/rpm

The spec (TOML, docs/sweeps.md):

    draws = 2                      # independent studies per cell (seeds SEED..SEED+draws-1)
    [base]                         # `phrilab simulate` options and world parameters
    preset = "paper-testing"
    conditions = ["C1", "C3"]
    participants = 4
    [vary]                         # the grid: every combination of these lists is one cell
    rpm = [3000, 4500]
    sensor_noise_scale = [1, 3]    # a world parameter (analysis.study.WorldSpec)

A cell is a StudySpec and its draws (analysis.study.draw_specs); its result is every draw's
summary (analysis.study.summarize) and their draws_document. Each finished cell is written
atomically to OUT/cells/KEY.json, KEY a hash of the cell's study spec and draws, so a sweep
that is run again (or was killed) computes only the cells not yet there. The engines: `local`
runs every pending study over the project's worker pool (analysis.study.simulate_studies);
`ray` (analysis.sweep_ray) runs each cell as a Ray task.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from analysis.study import (
    EFFECT_FIGURE_METRICS,
    SUMMARY_KEYS,
    StudySpec,
    WorldSpec,
    check_labels,
    draw_specs,
    draws_document,
    parse_world,
    plan_study,
    preset,
    simulate_studies,
    summarize,
)
from controller import __version__
from controller.errors import InputError

ENGINES = ("local", "ray")


def _as_int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(f"{key} must be an integer, got {value!r}")
    return value


def _as_float(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{key} must be a number, got {value!r}")
    return float(value)


def _as_str(key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise InputError(f"{key} must be a non-empty string, got {value!r}")
    return value


def _as_bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"{key} must be true or false, got {value!r}")
    return value


def _as_conditions(key: str, value: Any) -> str:
    """A list of names or "C1,C2" -> "C1,C2" (a string, so a cell's parameter is one value)."""
    names = value.split(",") if isinstance(value, str) else value
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"{key} must be a list of condition names or 'C1,C2', got {value!r}")
    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise InputError(f"{key}: give at least one condition name")
    return ",".join(names)


def _as_world(key: str, value: Any) -> str:
    """A table {KEY = VALUE} or 'KEY=VALUE,...' -> 'KEY=VALUE,...' (parse_world checks it)."""
    if isinstance(value, dict):
        value = ",".join(f"{k}={json.dumps(v)}" for k, v in value.items())  # true/false, numbers
    return _as_str(key, value)


# `phrilab simulate` option -> (StudySpec field, check/convert); preset is the base it starts from.
SIMULATE_OPTIONS: dict[str, tuple[str, Callable[[str, Any], Any]]] = {
    "preset": ("", _as_str),
    "seed": ("seed", _as_int),
    "participants": ("participants", _as_int),
    "reps": ("reps", _as_int),
    "conditions": ("conditions", _as_conditions),
    "material": ("material", _as_str),
    "rpm": ("rpm", _as_float),
    "labels": ("labels", _as_str),
    "rate": ("rate_hz", _as_float),
    "surface": ("surface_m", _as_float),
    "profile": ("profile", _as_str),
    "population": ("population", _as_str),
    "paired": ("paired", _as_bool),
    "world": ("world", _as_world),
}
WORLD_PARAMETERS: dict[str, Callable[[str, Any], Any]] = {
    f.name: (_as_bool if isinstance(getattr(WorldSpec(), f.name), bool) else _as_float)
    for f in fields(WorldSpec)
}
"""The world's parameters (analysis.study.WorldSpec), settable as keys of their own."""

PARAMETERS = (*SIMULATE_OPTIONS, *WORLD_PARAMETERS)


def _check_value(where: str, key: str, value: Any) -> Any:
    if key in SIMULATE_OPTIONS:
        return SIMULATE_OPTIONS[key][1](where, value)
    if key in WORLD_PARAMETERS:
        return WORLD_PARAMETERS[key](where, value)
    raise InputError(
        f"{where}: unknown parameter {key!r} (phrilab simulate options: "
        f"{', '.join(SIMULATE_OPTIONS)}; world parameters: {', '.join(WORLD_PARAMETERS)})"
    )


def study_spec(options: dict[str, Any]) -> StudySpec:
    """The StudySpec of checked options (keys of PARAMETERS): the preset, the simulate options
    over it, then the world: the preset's, the `world` option over it, single keys over that."""
    name = options.get("preset", "paper-testing")
    overrides: dict[str, Any] = {}
    for key, value in options.items():
        if key in SIMULATE_OPTIONS and key not in ("preset", "world"):
            field_name = SIMULATE_OPTIONS[key][0]
            overrides[field_name] = tuple(value.split(",")) if key == "conditions" else value
    base = preset(name, **overrides)
    world = parse_world(options["world"]) if "world" in options else base.world
    singles = {k: v for k, v in options.items() if k in WORLD_PARAMETERS}
    if singles:
        world = WorldSpec(**{**asdict(world), **singles})
    world.validate()
    return preset(name, **overrides, world=world)


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its parameters (the [vary] values) and its studies."""

    index: int  # 0-based, in grid order
    params: dict[str, Any]
    spec: StudySpec
    draws: int

    @property
    def key(self) -> str:
        """A stable name of what this cell computes (its study spec and draws)."""
        text = json.dumps({"spec": asdict(self.spec), "draws": self.draws}, sort_keys=True)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class Sweep:
    base: dict[str, Any]
    vary: dict[str, list[Any]]
    draws: int
    cells: list[Cell]

    def to_dict(self) -> dict[str, Any]:
        return {"draws": self.draws, "base": self.base, "vary": self.vary}


def _resolve_path(value: str, root: Path | None) -> str:
    """A file named relative to the spec file's folder (names without a suffix are presets)."""
    if root is None or not Path(value).suffix or Path(value).is_absolute():
        return value
    return str(root / value)


def parse_sweep(raw: dict[str, Any], root: Path | None = None) -> Sweep:
    """A sweep from its spec's table (tomllib's); `root`: the folder relative material and model
    files are found in. Every cell's study is checked before any work."""
    unknown = sorted(set(raw) - {"base", "vary", "draws"})
    if unknown:
        raise InputError(f"sweep spec: unknown key {unknown[0]!r} (base, vary, draws)")
    draws = _as_int("draws", raw.get("draws", 1))
    if draws < 1:
        raise InputError(f"draws must be >= 1, got {draws}")
    base_raw = raw.get("base", {})
    if not isinstance(base_raw, dict):
        raise InputError("[base] must be a table of phrilab simulate options")
    base = {k: _check_value(f"base.{k}", k, v) for k, v in base_raw.items()}
    vary_raw = raw.get("vary")
    if not isinstance(vary_raw, dict) or not vary_raw:
        raise InputError("[vary]: the grid is empty (give at least one parameter and its values)")
    vary: dict[str, list[Any]] = {}
    for key, values in vary_raw.items():
        if not isinstance(values, list) or not values:
            raise InputError(f"vary.{key}: give a non-empty list of values, got {values!r}")
        vary[key] = [_check_value(f"vary.{key}[{i}]", key, v) for i, v in enumerate(values)]
        if len(set(map(repr, vary[key]))) != len(vary[key]):
            raise InputError(f"vary.{key}: a value is given twice")
    for key in ("material", "labels"):
        if key in base:
            base[key] = _resolve_path(base[key], root)
        if key in vary:
            vary[key] = [_resolve_path(v, root) for v in vary[key]]
    try:
        study_spec(base)
    except InputError as exc:
        raise InputError(f"[base]: {exc}") from None
    # Each value alone over the base first, so an error names the key and value at fault.
    for key, values in vary.items():
        for i, value in enumerate(values):
            try:
                spec = study_spec({**base, key: value})
                plan_study(spec)
                check_labels(spec.labels, spec.rate_hz)
            except InputError as exc:
                raise InputError(f"vary.{key}[{i}] = {value!r}: {exc}") from None
    cells = []
    for index, combo in enumerate(itertools.product(*vary.values())):
        params = dict(zip(vary, combo, strict=True))
        try:
            spec = study_spec({**base, **params})
            plan_study(spec)
        except InputError as exc:
            raise InputError(f"cell {params}: {exc}") from None
        cells.append(Cell(index, params, spec, draws))
    return Sweep(base, vary, draws, cells)


def load_sweep(path: str | Path) -> Sweep:
    """parse_sweep of a TOML file (relative files in it are relative to its folder)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read sweep spec {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"sweep spec {path}: not valid TOML: {exc}") from None
    return parse_sweep(raw, path.parent)


# ---------------------------------------------------------------------------- running


def simulate_cell(spec: StudySpec, draws: int) -> list[dict[str, Any]]:
    """Every draw's summary of one cell, simulated in this process (a Ray task's body)."""
    return [summarize(r) for r in simulate_studies(draw_specs(spec, draws), jobs=1)]


CellDone = Callable[[Cell, list[dict[str, Any]]], None]


def run_local(cells: Sequence[Cell], on_cell: CellDone, jobs: int = 0) -> None:
    """Every study of these cells over one worker pool (analysis.study.simulate_studies);
    on_cell(cell, summaries) as each cell's last draw is done, in grid order."""
    studies: Iterator[Any] = simulate_studies(
        [s for c in cells for s in draw_specs(c.spec, c.draws)], jobs
    )
    for cell in cells:
        on_cell(cell, [summarize(next(studies)) for _ in range(cell.draws)])


def _write_json(path: Path, document: Any) -> None:
    """Atomically: a temporary file in the same folder, renamed over `path`."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps(document, indent=1, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _cell_document(cell: Cell, summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    specs = draw_specs(cell.spec, cell.draws)
    return {"params": cell.params, "key": cell.key, **draws_document(specs, summaries)}


def open_sweep_folder(out: str | Path) -> Path:
    """The sweep folder: new, empty, or one a sweep wrote (it has cells/)."""
    dest = Path(out).expanduser()
    if dest.exists():
        if not dest.is_dir():
            raise InputError(f"output {dest} is not a folder")
        if any(dest.iterdir()) and not (dest / "cells").is_dir():
            raise InputError(f"output folder {dest} is not empty and holds no sweep (no cells/)")
    (dest / "cells").mkdir(parents=True, exist_ok=True)
    return dest


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    engine: str = "local",
    address: str | None = None,
    jobs: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run the cells not yet in `out`, then write the sweep's results (write_results) and
    return its document: {"engine", "resumed": cells found done, "cells": [cell documents]}.
    progress(done, total) in cells, done counting the resumed ones."""
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r} ({', '.join(ENGINES)})")
    if address is not None and engine != "ray":
        raise InputError("--address is for the ray engine")
    dest = open_sweep_folder(out)
    _write_json(dest / "spec.json", {"format": "phrilab-sweep", **sweep.to_dict()})
    pending = [c for c in sweep.cells if not (dest / "cells" / f"{c.key}.json").exists()]
    resumed = len(sweep.cells) - len(pending)
    done = [resumed]
    if progress:
        progress(resumed, len(sweep.cells))
    t0 = time.perf_counter()

    def finished(cell: Cell, summaries: list[dict[str, Any]]) -> None:
        record = {
            "format": "phrilab-sweep-cell",
            "software_version": __version__,
            "engine": engine,
            "index": cell.index,
            "spec": asdict(cell.spec),
            "wall_s": time.perf_counter() - t0,  # since this run started
            "summaries": summaries,
            "document": _cell_document(cell, summaries),
        }
        _write_json(dest / "cells" / f"{cell.key}.json", record)
        done[0] += 1
        if progress:
            progress(done[0], len(sweep.cells))

    if pending and engine == "local":
        run_local(pending, finished, jobs)
    elif pending:
        from analysis.sweep_ray import run_ray  # Ray is imported by the ray engine only

        run_ray(pending, finished, address)
    document = {
        "engine": engine,
        "resumed": resumed,
        "cells": [read_cell(dest, c)["document"] for c in sweep.cells],
    }
    write_results(sweep, document, dest)
    return document


def read_cell(dest: Path, cell: Cell) -> dict[str, Any]:
    path = dest / "cells" / f"{cell.key}.json"
    try:
        record: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"sweep cell file {path}: cannot be read ({exc})") from None
    return record


# ---------------------------------------------------------------------------- results


def cell_rows(sweep: Sweep, dest: Path) -> list[dict[str, Any]]:
    """One row per cell and draw: "cell" (its key), "cell_index", "draw" (1-based),
    "draw_seed", the cell's parameters (their [vary] names), per condition C the summary's
    "C.METRIC" (population mean), "C.n" (valid trials), "C.n_participants", "C.n_excluded",
    "C.max_depth_mm", and "effect.METRIC.C" (relative change against the reference)."""
    rows = []
    for cell in sweep.cells:
        record = read_cell(dest, cell)
        for d, (summary, spec) in enumerate(
            zip(record["summaries"], draw_specs(cell.spec, cell.draws), strict=True)
        ):
            row: dict[str, Any] = {
                "cell": cell.key,
                "cell_index": cell.index,
                "draw": d + 1,
                "draw_seed": spec.seed,
            }
            row.update(cell.params)
            row["reference"] = summary["reference"]
            for name, c in summary["conditions"].items():
                for key in SUMMARY_KEYS:
                    row[f"{name}.{key}"] = c[key]
                row[f"{name}.n"] = c["n"]
                row[f"{name}.n_participants"] = c["n_participants"]
                row[f"{name}.n_excluded"] = len(c["excluded"])
                row[f"{name}.max_depth_mm"] = c["max_depth_mm"]
            for key in SUMMARY_KEYS:
                for name, e in summary["effects"][key].items():
                    row[f"effect.{key}.{name}"] = e
            rows.append(row)
    return rows


def effect_series(
    sweep: Sweep, rows: Sequence[dict[str, Any]], param: str, metric: str
) -> dict[str, dict[Any, list[float]]]:
    """{condition: {value of `param`: every cell's and draw's effect at it}} (other parameters
    pooled), for the non-reference conditions."""
    out: dict[str, dict[Any, list[float]]] = {}
    for row in rows:
        for col, effect in row.items():
            prefix = f"effect.{metric}."
            if not col.startswith(prefix) or effect is None:
                continue
            name = col[len(prefix) :]
            if name == row["reference"]:
                continue
            out.setdefault(name, {v: [] for v in sweep.vary[param]})[row[param]].append(effect)
    return out


def write_results(sweep: Sweep, document: dict[str, Any], dest: Path) -> list[Path]:
    """cells.parquet (cell_rows), sweep.json (the document and the spec), figures/
    effect-vs-PARAM.png/.svg per [vary] key (analysis.figures.effect_vs_parameter_figure) and
    report.html (analysis.report.sweep_report_html); each replaced atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from analysis.figures import effect_vs_parameter_figure, render
    from analysis.report import sweep_report_html

    rows = cell_rows(sweep, dest)
    fd, tmp = tempfile.mkstemp(prefix=".cells.parquet.", dir=dest)
    os.close(fd)
    try:
        columns = list(dict.fromkeys(k for r in rows for k in r))  # cells may differ in conditions
        pq.write_table(pa.Table.from_pylist([{k: r.get(k) for k in columns} for r in rows]), tmp)
        os.replace(tmp, dest / "cells.parquet")
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _write_json(dest / "sweep.json", {"spec": sweep.to_dict(), **document})
    (dest / "figures").mkdir(exist_ok=True)
    figures = {}
    for param in sweep.vary:
        series = {m: effect_series(sweep, rows, param, m) for m, _ in EFFECT_FIGURE_METRICS}
        fig = effect_vs_parameter_figure(
            param, sweep.vary[param], EFFECT_FIGURE_METRICS, series, rows[0]["reference"]
        )
        png, svg = render(fig)
        name = f"effect-vs-{param}"
        for suffix, data in ((".png", png), (".svg", svg)):
            fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=dest / "figures")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, dest / "figures" / f"{name}{suffix}")
        figures[name] = (param, png)
    html = sweep_report_html(sweep.to_dict(), document, figures)
    fd, tmp = tempfile.mkstemp(prefix=".report.html.", dir=dest)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(html)
    os.replace(tmp, dest / "report.html")
    return [dest / "cells.parquet", dest / "sweep.json", dest / "report.html"]


__all__ = [
    "ENGINES",
    "PARAMETERS",
    "SIMULATE_OPTIONS",
    "WORLD_PARAMETERS",
    "Cell",
    "Sweep",
    "cell_rows",
    "load_sweep",
    "parse_sweep",
    "run_local",
    "run_sweep",
    "simulate_cell",
    "study_spec",
    "write_results",
]
