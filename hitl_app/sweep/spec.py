"""Sweep files: a base, axes over config keys, replicates, and what is run.

A sweep file (TOML or JSON) is validated with ``extra="forbid"``; every error names its field
path on one line (``sweep.toml: axes.1.random.n: Input should be greater than or equal to 1``).
:func:`plan_sweep` expands it into tasks (one per cell x replicate), building and validating
every cell's config before anything runs, so a bad value fails in a second, not an hour in::

    name = "forgetting"
    run = "simulate"                      # or "replay" (then: logs = "DIR")
    [base]
    preset = "paper"                      # or study = "quick-study", or config = "cfg.toml"
    set = ["scenario.duration_s=30"]      # applied to every cell
    [[axes]]
    key = "controller.forgetting"         # any dotted SessionConfig key, or participant_model
    values = [0.97, 0.985, 0.995]         # a grid ...
    [[axes]]
    key = "controller.stability_margin"
    random = { low = 0.01, high = 0.2, n = 4, log = true }   # ... or seeded random samples
    [replicates]
    seeds = [0, 1, 2]                     # or n = 3 (seeds 0..2; a study: participants 0..2)

Cells are the cartesian product of the axes, numbered in that order (the last axis fastest).
Random samples are drawn from ``SeedSequence([seed, axis index])``: the same file, the same
cells on every machine.
"""

from __future__ import annotations

import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from hitl_app.config import (
    CONTROLLER_MODES,
    ControllerMode,
    SessionConfig,
    StrictModel,
    apply_overrides,
    beyond_reason,
    format_validation,
    load_config,
    load_preset,
    participant_model_names,
    read_text,
    with_participant_model,
)
from hitl_app.errors import ConfigError

SAFE_NAME = r"^[A-Za-z0-9_-]{1,64}$"
PARTICIPANT_MODEL = "participant_model"  # the axis key that swaps the participant model
SWEEP_PRESET_DIR = "sweeps"
#: Tasks a sweep may have: each holds its validated configs in memory until it has run
#: (about 21 kB a task, measured: 20,000 tasks took 0.5 GB and 21 s to plan), so the bound
#: keeps a plan near 1 GB of a 24 GB machine, beside the workers, and its check under a minute.
MAX_TASKS = 50_000


class RandomAxis(StrictModel):
    """``n`` seeded samples, uniform in [low, high] (or in log space with ``log``)."""

    low: float = Field(description="smallest value")
    high: float = Field(description="largest value")
    n: Annotated[int, Field(ge=1, le=10_000)] = Field(description="number of samples")
    log: bool = Field(default=False, description="uniform in log(value); low must be > 0")
    integer: bool = Field(default=False, description="round the samples to integers")

    @model_validator(mode="after")
    def _range(self) -> RandomAxis:
        if self.high < self.low:
            raise ValueError(f"high ({self.high:g}) must be >= low ({self.low:g})")
        if self.log and self.low <= 0:
            raise ValueError(f"log sampling needs low > 0, got {self.low:g}")
        return self


class Axis(StrictModel):
    """One axis of the sweep: a config key and its values (a grid or random samples)."""

    key: str = Field(
        min_length=1,
        description=(
            "a dotted SessionConfig key (game.x0, controller.forgetting, human.noise_std, ...)"
            " or participant_model (a built-in participant model's name)"
        ),
    )
    values: list[Any] | None = Field(
        default=None,
        min_length=1,
        description=(
            "the grid: numbers, lists, ...; a string is read as --set reads a value (JSON if"
            ' it parses, so "null" is null, else the text)'
        ),
    )
    random: RandomAxis | None = Field(default=None, description="seeded random samples instead")
    labels: list[str] | None = Field(
        default=None, description="a short name per value, for the table and the figures"
    )

    @model_validator(mode="after")
    def _one_kind(self) -> Axis:
        if (self.values is None) == (self.random is None):
            raise ValueError("give exactly one of values (a grid) or random (samples)")
        if self.labels is not None:
            if self.values is None:
                raise ValueError("labels need values (random samples are their own labels)")
            if len(self.labels) != len(self.values):
                raise ValueError(
                    f"labels has {len(self.labels)} entries, values {len(self.values)}"
                )
        if self.key == PARTICIPANT_MODEL and self.values is not None:
            known = participant_model_names()
            bad = [v for v in self.values if v not in known]
            if bad:
                raise ValueError(f"unknown participant model(s) {bad}; known: {', '.join(known)}")
        return self


class Base(StrictModel):
    """What every cell starts from: a session preset, a config file or a study."""

    preset: str | None = Field(default=None, description="a built-in session preset (paper)")
    config: str | None = Field(
        default=None, description="a session config file (relative to the sweep file)"
    )
    study: str | None = Field(
        default=None,
        description=(
            "a built-in study or a study file: replicates are its simulated participants"
            " (trial 1 of its first block), its conditions the modes"
        ),
    )
    participant_model: str | None = Field(
        default=None, description="the simulated participant's model for every cell"
    )
    set: list[str] = Field(default=[], description="KEY=VALUE settings applied to every cell")

    @model_validator(mode="after")
    def _one_source(self) -> Base:
        given = [k for k in ("preset", "config", "study") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of preset, config or study, got {', '.join(given)}")
        if self.participant_model is not None and self.participant_model not in (
            participant_model_names()
        ):
            known = ", ".join(participant_model_names())
            raise ValueError(
                f"unknown participant model {self.participant_model!r}; known: {known}"
            )
        bad = [s for s in self.set if "=" not in s]
        if bad:
            raise ValueError(f"set takes KEY=VALUE strings, got {bad}")
        return self


class Replicates(StrictModel):
    """The replicates of every cell: seeds (a preset or config) or participants (a study)."""

    seeds: list[Annotated[int, Field(ge=0, le=2**63 - 1)]] | None = Field(
        default=None, min_length=1, description="the seeds (a preset or config base)"
    )
    n: Annotated[int, Field(ge=1, le=100_000)] | None = Field(
        default=None, description="seeds 0..n-1, or a study's participants 0..n-1"
    )

    @model_validator(mode="after")
    def _one(self) -> Replicates:
        if self.seeds is not None and self.n is not None:
            raise ValueError("give one of seeds or n")
        if self.seeds is not None and len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds must be distinct")
        return self


class SweepSpec(StrictModel):
    """A parameter study: the cells (axes) x replicates of a base, simulated or replayed."""

    name: str = Field(pattern=SAFE_NAME, description="the sweep's name (its default folder)")
    description: str = Field(default="", description="free text")
    run: Literal["simulate", "replay"] = Field(
        default="simulate",
        description=(
            "simulate: headless runs of every mode; replay: every log of `logs` re-run with"
            " the cell's settings as what-ifs (--set)"
        ),
    )
    logs: str | None = Field(
        default=None, description="the folder of session logs a replay sweep reads"
    )
    base: Base = Base()
    axes: list[Axis] = Field(default=[], description="the axes; cells are their product")
    replicates: Replicates = Replicates()
    modes: list[ControllerMode] | None = Field(
        default=None,
        min_length=1,
        description="controller modes each cell runs (default: all three; not with a study)",
    )
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = Field(
        default=0, description="seed of the random axes"
    )
    figures: list[str] | None = Field(
        default=None,
        description=(
            "metrics plotted against each axis (columns of the table); default: rmse_after and"
            " J_g_after (simulate), whatif_accepted and whatif_final_J_g (replay)"
        ),
    )

    @model_validator(mode="after")
    def _consistent(self) -> SweepSpec:
        keys = [a.key for a in self.axes]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise ValueError(f"axes repeat the key(s) {dup}")
        if self.run == "replay":
            if self.logs is None:
                raise ValueError("a replay sweep needs logs = a folder of session logs")
            if any(getattr(self.base, k) for k in ("preset", "config", "study")):
                raise ValueError("a replay sweep's base is each log's own config (no base source)")
            if self.base.participant_model or PARTICIPANT_MODEL in keys:
                raise ValueError("a replay re-analyses logged sessions: no participant_model")
            if self.replicates.seeds is not None or self.replicates.n is not None:
                raise ValueError("a replay sweep's replicates are its logs (no replicates)")
            if self.modes is not None:
                raise ValueError("a replay sweep's modes are the logged conditions (no modes)")
        else:
            if self.logs is not None:
                raise ValueError("logs is for run = 'replay'")
            if self.base.study is not None and self.modes is not None:
                raise ValueError("a study base runs its own conditions: no modes")
            if self.base.study is not None and self.replicates.seeds is not None:
                raise ValueError("a study's replicates are participants: use n, not seeds")
        unknown = [m for m in self.figures or () if m not in FIGURE_METRICS[self.run]]
        if unknown:
            known = ", ".join(FIGURE_METRICS[self.run])
            raise ValueError(f"figures: unknown metric(s) {unknown}; known: {known}")
        return self

    @property
    def plotted(self) -> list[str]:
        """The metrics the figures plot."""
        if self.figures is not None:
            return list(self.figures)
        return (
            ["rmse_after", "J_g_after"]
            if self.run == "simulate"
            else ["whatif_accepted", "whatif_final_J_g"]
        )


#: The metrics a figure can plot, per kind of sweep (columns of the table).
FIGURE_METRICS = {
    "simulate": (
        "rmse",
        "rmse_before",
        "rmse_after",
        "J_g",
        "J_g_after",
        "settle_s",
        "adaptations_accepted",
        "adaptations_rejected",
        "design_nash_solves",
        "share_of_oracle",
        "final_K_h_rel_error",
    ),
    "replay": (
        "rmse",
        "whatif_accepted",
        "whatif_rejected",
        "logged_accepted",
        "logged_rejected",
        "whatif_nash_solves",
        "whatif_final_J_g",
        "logged_final_J_g",
    ),
}


# --------------------------------------------------------------------------- loading
def validate_sweep(data: dict[str, Any], *, source: str = "sweep") -> SweepSpec:
    """Validate plain data; :class:`ConfigError` naming every bad field, one line each."""
    try:
        return SweepSpec.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation(err, source)) from None
    except RecursionError as err:
        raise ConfigError(f"{source}: {beyond_reason(err)}") from None


def is_sweep_data(data: dict[str, Any]) -> bool:
    """Whether plain data looks like a sweep file (rather than a config or a study)."""
    return bool(set(data) & {"axes", "replicates", "base"}) or data.get("run") in (
        "simulate",
        "replay",
    )


def sweep_names() -> list[str]:
    """The built-in sweeps (``hitl_app/presets/sweeps/*.toml``)."""
    folder = resources.files("hitl_app") / "presets" / SWEEP_PRESET_DIR
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_sweep(name_or_path: str | Path) -> tuple[SweepSpec, Path]:
    """A sweep from a built-in name (``jg-choice``) or a file; with the folder its relative
    paths (``base.config``, ``logs``) are read from (the file's folder, or the working one)."""
    text = str(name_or_path)
    p = Path(text)
    if text in sweep_names() and not p.is_file():
        res = resources.files("hitl_app") / "presets" / SWEEP_PRESET_DIR / f"{text}.toml"
        try:
            data = tomllib.loads(res.read_text())
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"sweep preset {text}: not valid TOML: {err}") from None
        return validate_sweep(data, source=f"sweep preset {text}"), Path.cwd()
    if not p.is_file():
        raise ConfigError(
            f"{text}: no such sweep file and no built-in sweep (known: {', '.join(sweep_names())})"
        )
    raw = read_text(p)
    try:
        data = json.loads(raw) if p.suffix == ".json" else tomllib.loads(raw)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        kind = "JSON" if p.suffix == ".json" else "TOML"
        raise ConfigError(f"{p}: not valid {kind}: {err}") from None
    except (RecursionError, ValueError, OverflowError) as err:  # deep nesting, long numbers
        raise ConfigError(f"{p}: {beyond_reason(err)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a table at the top level")
    return validate_sweep(data, source=str(p)), p.resolve().parent


# --------------------------------------------------------------------------- expansion
def axis_values(spec: SweepSpec, i: int) -> list[Any]:
    """The values of axis ``i``: its grid, or its seeded random samples."""
    a = spec.axes[i]
    if a.values is not None:
        return list(a.values)
    r = a.random
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, i, 0x5EE9]))
    u = rng.uniform(size=r.n)
    v = (
        np.exp(np.log(r.low) + u * (np.log(r.high) - np.log(r.low)))
        if r.log
        else r.low + u * (r.high - r.low)
    )
    return [int(round(x)) for x in v] if r.integer else [float(x) for x in v]


def axis_labels(spec: SweepSpec, i: int) -> list[str]:
    """A short text per value of axis ``i`` (its labels, or the value as JSON)."""
    a = spec.axes[i]
    if a.labels is not None:
        return list(a.labels)
    return [value_text(v) for v in axis_values(spec, i)]


def value_text(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return v if isinstance(v, str) else json.dumps(v)


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its index and one value per axis (in the axes' order)."""

    index: int
    values: tuple[Any, ...]
    labels: tuple[str, ...]


def cells_of(spec: SweepSpec) -> list[Cell]:
    """Every cell: the product of the axes (one cell without axes)."""
    vals = [axis_values(spec, i) for i in range(len(spec.axes))]
    labs = [axis_labels(spec, i) for i in range(len(spec.axes))]
    idx = itertools.product(*(range(len(v)) for v in vals))
    return [
        Cell(
            c,
            tuple(vals[a][j] for a, j in enumerate(js)),
            tuple(labs[a][j] for a, j in enumerate(js)),
        )
        for c, js in enumerate(idx)
    ]


def cell_overrides(spec: SweepSpec, cell: Cell) -> list[str]:
    """The cell's settings as ``KEY=VALUE`` overrides (participant_model excepted)."""
    return [
        f"{a.key}={v if isinstance(v, str) else json.dumps(v)}"
        for a, v in zip(spec.axes, cell.values, strict=True)
        if a.key != PARTICIPANT_MODEL
    ]


def _cell_model(spec: SweepSpec, cell: Cell) -> str | None:
    for a, v in zip(spec.axes, cell.values, strict=True):
        if a.key == PARTICIPANT_MODEL:
            return v
    return spec.base.participant_model


@dataclass(frozen=True)
class SimTask:
    """One cell x replicate of a simulate sweep: the config of each mode (or condition)."""

    cell: int
    replicate: str  # "seed 3", "participant 12"
    configs: tuple[tuple[str, SessionConfig], ...]


@dataclass(frozen=True)
class ReplayTask:
    """One cell x log of a replay sweep."""

    cell: int
    replicate: str  # the log's path relative to the logs folder
    path: str
    overrides: tuple[str, ...]


@dataclass
class SweepPlan:
    spec: SweepSpec
    cells: list[Cell]
    tasks: list[SimTask | ReplayTask] = field(default_factory=list)
    replicates: list[str] = field(default_factory=list)  # in their order

    @property
    def settings(self) -> list[str]:
        return [a.key for a in self.spec.axes]


def _say(spec: SweepSpec, cell: Cell, source: str) -> str:
    if not spec.axes:
        return source
    what = ", ".join(f"{a.key}={lab}" for a, lab in zip(spec.axes, cell.labels, strict=True))
    return f"{source}: cell {cell.index} ({what})"


def _apply(cfg: SessionConfig, overrides: list[str], where: str) -> SessionConfig:
    try:
        return apply_overrides(cfg, overrides)
    except ConfigError as err:
        msg = str(err).replace("\n", "; ")
        raise ConfigError(f"{where}: {msg}") from None


def plan_sweep(spec: SweepSpec, base_dir: Path | str = ".", *, source: str = "sweep") -> SweepPlan:
    """Every task of the sweep, each cell's config built and validated (:class:`ConfigError`
    naming the cell and the setting otherwise); writes nothing."""
    base_dir = Path(base_dir)
    n_cells = math.prod(len(axis_values(spec, i)) for i in range(len(spec.axes)))
    if n_cells > MAX_TASKS:  # before the product is built
        raise ConfigError(f"{source}: {n_cells} cells; at most {MAX_TASKS}")
    cells = cells_of(spec)
    plan = SweepPlan(spec, cells)
    if spec.run == "replay":
        folder = Path(spec.logs)
        folder = folder if folder.is_absolute() else base_dir / folder
        if not folder.is_dir():
            raise ConfigError(f"{source}: logs: {folder} is not a folder")
        logs = sorted(p for p in folder.rglob("*.mcap") if p.is_file())
        if not logs:
            raise ConfigError(f"{source}: logs: no session log (*.mcap) in {folder}")
        probe = load_preset("paper")  # the settings must exist (each log's config is checked
        for cell in cells:  # again, per log, when it is replayed)
            _apply(probe, [*spec.base.set, *cell_overrides(spec, cell)], _say(spec, cell, source))
        plan.replicates = [p.relative_to(folder).as_posix() for p in logs]
        for cell in cells:
            ov = (*spec.base.set, *cell_overrides(spec, cell))
            for rel, p in zip(plan.replicates, logs, strict=True):
                plan.tasks.append(ReplayTask(cell.index, rel, str(p), ov))
        _check_size(plan, source)
        return plan

    b = spec.base
    if b.study is not None:
        return _plan_study(spec, plan, base_dir, source)
    if b.config is not None:
        path = Path(b.config)
        base = load_config(path if path.is_absolute() else base_dir / path)
    else:
        base = load_preset(b.preset or "paper")
    base = _apply(base, list(b.set), f"{source}: base.set")
    seeds = spec.replicates.seeds or list(range(spec.replicates.n or 1))
    plan.replicates = [f"seed {s}" for s in seeds]
    modes = tuple(spec.modes or CONTROLLER_MODES)
    if len(seeds) * len(cells) > MAX_TASKS:  # before building every config
        raise ConfigError(f"{source}: {len(seeds) * len(cells)} tasks; at most {MAX_TASKS}")
    for cell in cells:
        model = _cell_model(spec, cell)
        cfg = with_participant_model(base, model) if model else base
        cfg = _apply(cfg, cell_overrides(spec, cell), _say(spec, cell, source))
        for s in seeds:
            c = cfg.model_copy(update={"seed": s})
            plan.tasks.append(
                SimTask(
                    cell.index,
                    f"seed {s}",
                    tuple(
                        (
                            m,
                            c.model_copy(
                                update={"controller": c.controller.model_copy(update={"mode": m})}
                            ),
                        )
                        for m in modes
                    ),
                )
            )
    _check_size(plan, source)
    return plan


def _plan_study(spec: SweepSpec, plan: SweepPlan, base_dir: Path, source: str) -> SweepPlan:
    from hitl_app.study.config import load_study, trial_config

    ref = spec.base.study
    study = load_study(ref if ref in _study_names() else str(_resolve(ref, base_dir)))
    scenario = study.blocks[0].resolve()
    n = spec.replicates.n or 1
    if n * len(plan.cells) > MAX_TASKS:
        raise ConfigError(f"{source}: {n * len(plan.cells)} tasks; at most {MAX_TASKS}")
    plan.replicates = [f"participant {i}" for i in range(n)]
    names = [c.name for c in study.conditions]
    for cell in plan.cells:
        model = _cell_model(spec, cell)
        overrides = [*spec.base.set, *cell_overrides(spec, cell)]
        where = _say(spec, cell, source)
        for i in range(n):
            configs = []
            for name in names:
                cfg = trial_config(
                    study, condition=name, scenario=scenario, participant_index=i, trial_index=0
                )
                cfg = with_participant_model(cfg, model) if model else cfg
                configs.append((name, _apply(cfg, overrides, where)))
            plan.tasks.append(SimTask(cell.index, f"participant {i}", tuple(configs)))
    _check_size(plan, source)
    return plan


def _study_names() -> list[str]:
    from hitl_app.study.config import study_names

    return study_names()


def _resolve(p: str, base_dir: Path) -> Path:
    path = Path(p)
    return path if path.is_absolute() else base_dir / path


def _check_size(plan: SweepPlan, source: str) -> None:
    if len(plan.tasks) > MAX_TASKS:
        raise ConfigError(f"{source}: {len(plan.tasks)} tasks; at most {MAX_TASKS}")


def describe(spec: SweepSpec, plan: SweepPlan) -> str:
    """One line: what the sweep runs."""
    axes = " x ".join(f"{a.key} ({len(axis_values(spec, i))})" for i, a in enumerate(spec.axes))
    return (
        f"sweep {spec.name}: {spec.run}, {len(plan.cells)} cell(s)"
        f"{' = ' + axes if axes else ''}, {len(plan.replicates)} replicate(s),"
        f" {len(plan.tasks)} task(s)"
    )
