"""The study file: conditions, blocks, practice, breaks, counterbalancing, simulated participants.

A study is a TOML (or JSON) file validated by :class:`StudyConfig` (pydantic, unknown keys are
errors, every setting has a default and says its unit). Built-in studies are TOML files in
``hitl_app/presets/studies/`` (``paper-study``, ``quick-study``); :func:`load_study` takes a
built-in name or a path. :func:`trial_config` builds the
:class:`~hitl_app.config.SessionConfig` of one trial: the study's game, controller, input and
live settings, the trial's condition applied to the controller, the block's scenario, the
simulated participant's cost (drawn per participant) and its change time (drawn per trial),
and the trial's seed, which depends only on the study seed, the participant index and the
trial index (:func:`trial_seed`), so that a condition's trial ``j`` and the other
condition's trial ``j`` of one participant share their seed: same noise, same change time.

Example (``[[...]]`` is a TOML array of tables)::

    id = "my-study"
    seed = 1
    counterbalance = "latin-square"
    conditions = [{ name = "adaptive", mode = "adaptive" },
                  { name = "adaptive-slow", mode = "adaptive", adaptation_period_s = 5 },
                  { name = "fixed", mode = "fixed" }]
    [[blocks]]
    scenario = "paper"      # a preset name, or an inline [blocks.scenario] table
    trials = 2              # repetitions per condition
    [practice]
    trials = 1
    duration_s = 30
    [breaks]
    duration_s = 60
    between = "conditions"
    [[questionnaires]]      # built-in: nasa-tlx, trust-jian (study/questionnaire.py)
    preset = "nasa-tlx"
    after = "condition"     # trial | condition | end
    [simulated]
    Q_h = [50, 0.2, 0.2]
    Q_h_spread = [0.3, 0, 0]
    change = { kind = "uniform", min_s = 50, max_s = 70 }
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError, create_model, field_validator, model_validator

from hitl_app.config import (
    MAX_DURATION_S,
    MAX_RATE_HZ,
    MAX_SEED,
    MIN_RATE_HZ,
    ControllerConfig,
    ControllerMode,
    CostChange,
    GameConfig,
    HumanConfig,
    InputConfig,
    LiveConfig,
    NonNegFloat,
    PositiveFloat,
    ScenarioConfig,
    SessionConfig,
    StrictModel,
    beyond_reason,
    format_validation,
    load_preset,
    participant_model,
    participant_model_names,
    preset_names,
    read_text,
)
from hitl_app.errors import ConfigError
from hitl_app.files import shown
from hitl_app.study.questionnaire import QuestionnaireUse

SAFE_ID = r"^[A-Za-z0-9_-]{1,64}$"
#: A trial's length: what a session may last (hitl_app.config.MAX_DURATION_S).
Duration = Annotated[float, Field(gt=0, le=MAX_DURATION_S)]
STUDY_PRESET_DIR = "studies"

# --------------------------------------------------------------------------- conditions
_OVERRIDES: dict[str, Any] = {}
for _key, _info in ControllerConfig.model_fields.items():
    if _key == "mode":
        continue
    _ann = Annotated[(_info.annotation, *_info.metadata)] if _info.metadata else _info.annotation
    _OVERRIDES[_key] = (
        _ann | None,
        Field(default=None, description=f"{_info.description}; null: the study's [controller]"),
    )

_ConditionBase = create_model("_ConditionBase", __base__=StrictModel, **_OVERRIDES)


class Condition(_ConditionBase):  # type: ignore[misc, valid-type]
    """One condition: a controller mode and any controller setting that differs from the
    study's ``[controller]`` (e.g. ``{name="adaptive-slow", mode="adaptive",
    adaptation_period_s=5}``)."""

    name: str = Field(
        default="",
        pattern=r"^$|" + SAFE_ID,
        description="condition name, part of the log file names ([A-Za-z0-9_-]); default: mode",
    )
    mode: ControllerMode = Field(
        default="adaptive", description=ControllerConfig.model_fields["mode"].description
    )

    @model_validator(mode="after")
    def _default_name(self) -> Condition:
        if not self.name:
            object.__setattr__(self, "name", self.mode)
        return self

    def controller(self, base: ControllerConfig) -> ControllerConfig:
        """``base`` with this condition's mode and every setting it sets (not None)."""
        update = {k: getattr(self, k) for k in _OVERRIDES if getattr(self, k) is not None}
        return base.model_copy(update={"mode": self.mode, **update})


# --------------------------------------------------------------------------- blocks
def _check_preset(value: str | ScenarioConfig) -> str | ScenarioConfig:
    if isinstance(value, str) and value not in preset_names():
        raise ValueError(f"unknown scenario preset {value!r}; known: {', '.join(preset_names())}")
    return value


class Block(StrictModel):
    """Trials on one scenario; every condition runs ``trials`` of them."""

    name: str = Field(default="", description="block name in the logs; default: block1, ...")
    scenario: str | ScenarioConfig = Field(
        default="paper", description="a scenario preset name, or an inline scenario table"
    )
    trials: Annotated[int, Field(ge=1)] = Field(
        default=1, description="trials of this block per condition (repetitions), 1"
    )
    duration_s: Duration | None = Field(
        default=None, description="trial length, s (at most 4 h); null: the scenario's duration_s"
    )
    laps: Annotated[int, Field(ge=1)] | None = Field(
        default=None, description="laps per trial (the lap is scaled), 1; null: the scenario's"
    )

    @field_validator("scenario")
    @classmethod
    def _known(cls, v: str | ScenarioConfig) -> str | ScenarioConfig:
        return _check_preset(v)

    def resolve(self) -> ScenarioConfig:
        """The block's scenario with its duration and laps applied."""
        return _resolve(self.scenario, self.duration_s, self.laps)


def _resolve(
    scenario: str | ScenarioConfig, duration_s: float | None, laps: int | None
) -> ScenarioConfig:
    sc = load_preset(scenario).scenario if isinstance(scenario, str) else scenario
    update: dict[str, Any] = {}
    if duration_s is not None:
        update["duration_s"] = duration_s
    if laps is not None:
        update["laps"] = laps
    return sc.model_copy(update=update) if update else sc


class PracticeConfig(StrictModel):
    """Practice trials: not analysed, flagged ``practice=true`` in their logs."""

    trials: Annotated[int, Field(ge=0)] = Field(
        default=1, description="number of practice trials, 1 (0: none)"
    )
    when: Literal["start", "each-condition"] = Field(
        default="start",
        description="start: before the first condition; each-condition: before every one",
    )
    condition: str | None = Field(
        default=None,
        description="condition practised; null: the condition that follows (in the order)",
    )
    scenario: str | ScenarioConfig | None = Field(
        default=None, description="scenario preset or table; null: the first block's"
    )
    duration_s: Duration | None = Field(
        default=None, description="practice trial length, s (at most 4 h); null: the scenario's"
    )
    laps: Annotated[int, Field(ge=1)] | None = Field(
        default=None, description="laps per practice trial, 1; null: the scenario's"
    )

    @field_validator("scenario")
    @classmethod
    def _known(cls, v: str | ScenarioConfig | None) -> str | ScenarioConfig | None:
        return v if v is None else _check_preset(v)


class BreakConfig(StrictModel):
    """Rest periods in the sequence (the console shows a countdown)."""

    duration_s: Annotated[float, Field(ge=0, le=MAX_DURATION_S)] = Field(
        default=60.0, description="length of a break, s (at most 4 h)"
    )
    between: Literal["conditions", "blocks", "trials", "none"] = Field(
        default="conditions", description="where breaks go (blocks: also between conditions)"
    )
    after_practice: bool = Field(default=False, description="a break after the practice")


# --------------------------------------------------------------------------- simulated people
class ChangeTime(StrictModel):
    """When a simulated participant's cost changes within a trial."""

    kind: Literal["none", "fixed", "uniform"] = Field(
        default="uniform", description="none: never; fixed: at min_s; uniform in [min_s, max_s]"
    )
    min_s: NonNegFloat = Field(default=50.0, description="earliest change, s after trial start")
    max_s: NonNegFloat = Field(default=70.0, description="latest change, s after trial start")

    @model_validator(mode="after")
    def _order(self) -> ChangeTime:
        if self.kind == "uniform" and self.max_s < self.min_s:
            raise ValueError(f"max_s ({self.max_s}) must be >= min_s ({self.min_s})")
        return self


class SimulatedConfig(StrictModel):
    """The population of simulated participants: log-normal costs around a median, seeded.

    Participant ``p`` has ``Q_h = Q_h_median * exp(Q_h_spread * z)`` with ``z ~ N(0, I)`` per
    entry (one draw per participant), and after the change ``Q_h_after`` likewise.
    """

    Q_h: list[NonNegFloat] = Field(
        default=[50.0, 0.2, 0.2], description="median of the initial Q_h diagonal, 1"
    )
    Q_h_spread: list[NonNegFloat] = Field(
        default=[0.3, 0.0, 0.0], description="sigma of ln Q_h per entry, 1 (0: no spread)"
    )
    Q_h_after: list[NonNegFloat] | None = Field(
        default=[0.5, 0.2, 0.2],
        description="median of Q_h after the change, 1; null: the cost never changes",
    )
    Q_h_after_spread: list[NonNegFloat] = Field(
        default=[0.3, 0.0, 0.0], description="sigma of ln Q_h_after per entry, 1"
    )
    change: ChangeTime = Field(default=ChangeTime(), description="time of the cost change")
    R_hh: PositiveFloat = Field(default=1.0, description="weight of the human's own input, 1")
    model: str = Field(
        default="typical",
        description=(
            "participant model (hitl_app/presets/participants: ideal, typical, keyboard, tracker,"
            " crossover): law, delay,"
            " lag, remnant and device of every simulated participant; the fields below"
            " override it"
        ),
    )
    noise_std: NonNegFloat | None = Field(
        default=None, description="std of the motor noise, input units; null: the model's"
    )
    noise_corr_s: NonNegFloat | None = Field(
        default=None, description="correlation time of the motor noise, s; null: the model's"
    )
    reaction_delay_s: NonNegFloat | None = Field(
        default=None, description="reaction delay, s; null: the model's"
    )

    @field_validator("model")
    @classmethod
    def _known_model(cls, v: str) -> str:
        if v not in participant_model_names():
            known = ", ".join(participant_model_names())
            raise ValueError(f"unknown participant model {v!r}; known: {known}")
        return v

    def human(self, Q_h: list[float], schedule: list[CostChange]) -> HumanConfig:
        """The simulated participant of this population with the cost Q_h and schedule."""
        own = {
            k: getattr(self, k)
            for k in ("noise_std", "noise_corr_s", "reaction_delay_s")
            if getattr(self, k) is not None
        }
        return HumanConfig(
            **(participant_model(self.model) | own), Q_h=Q_h, R_hh=self.R_hh, schedule=schedule
        )


# --------------------------------------------------------------------------- the study
#: A participant's trials at most (practice included): a day's work many times over, and
#: enough to keep the plan a few thousand steps at most.
MAX_TRIALS_PER_PARTICIPANT = 500


class StudyConfig(StrictModel):
    """A within-participant study of shared-control conditions (see the module docstring)."""

    id: str = Field(default="study", pattern=SAFE_ID, description="study id: folder and file names")
    description: str = Field(default="", description="free text for the experimenter")
    instructions: str | None = Field(
        default=None,
        max_length=4000,
        description=(
            "what the participant reads before the first practice (plain text, blank lines"
            " between paragraphs); null: the app's default text (gui/participant.py)"
        ),
    )
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] = Field(
        default=0, description="seed of every draw (0 to 2**63 - 1)"
    )
    rate_hz: Annotated[float, Field(ge=MIN_RATE_HZ, le=MAX_RATE_HZ)] = Field(
        default=25.0, description="loop rate of every trial, Hz (1 to 100)"
    )
    conditions: list[Condition] = Field(
        default=[Condition(mode="adaptive"), Condition(mode="fixed")],
        min_length=1,
        description="the conditions compared, each a controller mode plus settings",
    )
    counterbalance: Literal["latin-square", "williams", "none"] = Field(
        default="latin-square",
        description=(
            "condition orders: latin-square (cyclic rows), williams (also balanced for"
            " first-order carry-over), none (the listed order for all)"
        ),
    )
    blocks: list[Block] = Field(
        default=[Block()], min_length=1, description="blocks run for every condition, in order"
    )
    practice: PracticeConfig = PracticeConfig()
    breaks: BreakConfig = BreakConfig()
    game: GameConfig = Field(
        default=GameConfig(), description="the game and global objective (Q_g, R_g, x0)"
    )
    controller: ControllerConfig = Field(
        default=ControllerConfig(), description="RLS and adaptation settings of every condition"
    )
    input: InputConfig = InputConfig()
    live: LiveConfig = LiveConfig()
    simulated: SimulatedConfig = SimulatedConfig()
    questionnaires: list[QuestionnaireUse] = Field(
        default=[],
        max_length=20,
        description=(
            "questionnaires and where they come (after each trial, after each condition, at"
            ' the end): [[questionnaires]] preset = "nasa-tlx", after = "condition"'
        ),
    )

    @model_validator(mode="after")
    def _consistent(self) -> StudyConfig:
        names = [c.name for c in self.conditions]
        per_condition = sum(b.trials for b in self.blocks)
        practice = self.practice.trials * (
            len(names) if self.practice.when == "each-condition" else 1
        )
        total = len(names) * per_condition + practice
        if total > MAX_TRIALS_PER_PARTICIPANT:
            raise ValueError(
                f"a participant would run {total} trials ({len(names)} conditions x"
                f" {per_condition} + {practice} practice); at most"
                f" {MAX_TRIALS_PER_PARTICIPANT} per participant"
            )
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"condition names must be unique, repeated: {dup}")
        if self.practice.condition is not None and self.practice.condition not in names:
            raise ValueError(
                f"practice.condition {self.practice.condition!r} is no condition: {names}"
            )
        placed = [(u.questionnaire.name, u.after) for u in self.questionnaires]
        twice = sorted({f"{n} after {a}" for n, a in placed if placed.count((n, a)) > 1})
        if twice:
            raise ValueError(f"questionnaires placed twice at the same point: {twice}")
        n = self.game.n
        s = self.simulated
        for key in ("Q_h", "Q_h_spread", "Q_h_after", "Q_h_after_spread"):
            v = getattr(s, key)
            if v is not None and len(v) != n:
                raise ValueError(f"simulated.{key} must have {n} entries, got {len(v)}")
        return self

    def condition(self, name: str) -> Condition:
        """The condition called ``name``."""
        for c in self.conditions:
            if c.name == name:
                return c
        raise ConfigError(f"study {self.id}: no condition {name!r}")

    def practice_scenario(self) -> ScenarioConfig:
        """The practice trials' scenario."""
        p = self.practice
        if p.scenario is None:
            first = self.blocks[0]
            return _resolve(first.scenario, p.duration_s or first.duration_s, p.laps or first.laps)
        return _resolve(p.scenario, p.duration_s, p.laps)


# --------------------------------------------------------------------------- seeds and draws
def trial_seed(study_seed: int, participant_index: int, trial_index: int, practice: bool) -> int:
    """The seed of one trial: a hash of (study seed, participant index, trial index, practice).

    ``trial_index`` counts a condition's trials (0, 1, ...): the conditions' trial ``j`` of one
    participant share their seed, which pairs them (same noise, same change time).
    """
    ss = np.random.SeedSequence([study_seed, participant_index, trial_index, int(practice), 0x5EED])
    return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


def participant_cost(study: StudyConfig, participant_index: int) -> tuple[list, list | None]:
    """Diagonals of a simulated participant's Q_h before and after the change (drawn once)."""
    s = study.simulated
    rng = np.random.default_rng(np.random.SeedSequence([study.seed, participant_index, 0xC057]))
    n = len(s.Q_h)
    z0, z1 = rng.standard_normal(n), rng.standard_normal(n)
    before = np.asarray(s.Q_h) * np.exp(np.asarray(s.Q_h_spread) * z0)
    if s.Q_h_after is None:
        return before.tolist(), None
    after = np.asarray(s.Q_h_after) * np.exp(np.asarray(s.Q_h_after_spread) * z1)
    return before.tolist(), after.tolist()


def change_time(
    study: StudyConfig, participant_index: int, trial_index: int, practice: bool
) -> float | None:
    """When the simulated participant's cost changes in this trial, s (None: never)."""
    c = study.simulated.change
    if c.kind == "none" or study.simulated.Q_h_after is None:
        return None
    if c.kind == "fixed":
        return c.min_s
    ss = np.random.SeedSequence([study.seed, participant_index, trial_index, int(practice), 0x71AE])
    return float(np.random.default_rng(ss).uniform(c.min_s, c.max_s))


def trial_config(
    study: StudyConfig,
    *,
    condition: str,
    scenario: ScenarioConfig,
    participant_index: int,
    trial_index: int,
    practice: bool = False,
    simulated: bool = True,
) -> SessionConfig:
    """The session config of one trial.

    Parameters
    ----------
    study
        The study.
    condition
        Name of the condition: its mode and settings are applied to ``study.controller``.
    scenario
        The trial's scenario (:meth:`Block.resolve`, :meth:`StudyConfig.practice_scenario`).
    participant_index
        0-based index of the participant in the study (seeds, drawn cost).
    trial_index
        0-based index of the trial within its condition (or within the practice).
    practice
        A practice trial (its own seeds).
    simulated
        The participant is simulated: ``human`` is its drawn cost and change; otherwise the
        population median without a change (the offline design's assumption).
    """
    s = study.simulated
    if simulated:
        before, after = participant_cost(study, participant_index)
        t_change = change_time(study, participant_index, trial_index, practice)
        schedule = (
            [CostChange(t_s=t_change, Q_h=after)]
            if after is not None and t_change is not None
            else []
        )
    else:
        before, schedule = list(s.Q_h), []
    human = s.human(before, schedule)
    return SessionConfig(
        rate_hz=study.rate_hz,
        seed=trial_seed(study.seed, participant_index, trial_index, practice),
        game=study.game,
        human=human,
        # the automation's prior is the population's cost, never the participant's own
        controller=study.condition(condition)
        .controller(study.controller)
        .model_copy(update={"design_Q_h": list(s.Q_h)}),
        input=study.input,
        live=study.live,
        scenario=scenario,
    )


# --------------------------------------------------------------------------- loading
def read_data(path: str | Path) -> dict[str, Any]:
    """The plain data of a TOML or JSON file; :class:`ConfigError` with one line if unreadable."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{shown(p)}: no such file")
    text = read_text(p)
    try:
        data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        kind = "JSON" if p.suffix == ".json" else "TOML"
        raise ConfigError(f"{shown(p)}: not valid {kind}: {err}") from None
    except (RecursionError, ValueError, OverflowError) as err:  # deep nesting, long numbers
        raise ConfigError(f"{shown(p)}: {beyond_reason(err)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{shown(p)}: expected a table at the top level")
    return data


def validate_study(data: dict[str, Any], *, source: str = "study") -> StudyConfig:
    """Validate plain data; :class:`ConfigError` naming every bad field, one line each."""
    try:
        return StudyConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation(err, source)) from None
    except RecursionError as err:
        raise ConfigError(f"{source}: {beyond_reason(err)}") from None


def is_study_data(data: dict[str, Any]) -> bool:
    """Whether plain data looks like a study file rather than a session config."""
    only_study = set(StudyConfig.model_fields) - set(SessionConfig.model_fields)
    only_session = set(SessionConfig.model_fields) - set(StudyConfig.model_fields)
    keys = set(data)
    return bool(keys & only_study) and not (keys & only_session)


def study_names() -> list[str]:
    """Names of the built-in studies (TOML files in ``hitl_app/presets/studies``)."""
    folder = resources.files("hitl_app") / "presets" / STUDY_PRESET_DIR
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_study(name_or_path: str | Path) -> StudyConfig:
    """A study from a built-in name (``paper-study``) or a TOML/JSON file path."""
    text = str(name_or_path)
    if text in study_names() and not Path(text).is_file():
        res = resources.files("hitl_app") / "presets" / STUDY_PRESET_DIR / f"{text}.toml"
        try:
            data = tomllib.loads(res.read_text())
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"study preset {text}: not valid TOML: {err}") from None
        return validate_study(data, source=f"study preset {text}")
    p = Path(text)
    if not p.is_file():
        raise ConfigError(
            f"{text}: no such study file and no built-in study (known: {', '.join(study_names())})"
        )
    return validate_study(read_data(p), source=str(p))
