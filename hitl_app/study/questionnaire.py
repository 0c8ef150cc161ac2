"""Questionnaires as data: their items, how an answer is checked, and how they are scored.

A questionnaire is a TOML table validated by :class:`Questionnaire` (pydantic, unknown keys
are errors): a name, a title, a text shown before the first item, its source, and its items,
each one of four types:

=========  ===================================================================  ==============
type       what the participant does                                            the answer
=========  ===================================================================  ==============
likert     picks one of ``points`` labelled boxes (every point labelled, or     int 1..points
           only the two ends)
slider     a visual-analogue scale from ``min`` to ``max`` in ``step``, an      number
           anchor at each end, no mark until the participant puts it there
choice     picks one of ``options``                                             the option
text       types free text (at most ``max_length`` characters)                  str
=========  ===================================================================  ==============

A required item cannot be left without an answer. The score (:func:`score_answers`) is the
mean or sum of the likert and slider answers, reverse-keyed items mirrored
(``points + 1 - v``, ``min + max - v``); choice and text items are never scored.

Built-in questionnaires are TOML files in ``hitl_app/presets/questionnaires/``
(:func:`questionnaire_names`): ``nasa-tlx`` (raw TLX: Hart and Staveland 1988, Hart 2006)
and ``trust-jian`` (Jian, Bisantz and Drury 2000). A study places them with
``[[questionnaires]]`` (:class:`QuestionnaireUse`).
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from hitl_app.config import StrictModel, format_validation
from hitl_app.errors import ConfigError

QUESTIONNAIRE_PRESET_DIR = "questionnaires"
ITEM_ID = r"^[A-Za-z0-9_-]{1,40}$"
MAX_TEXT = 1000  # characters of a free-text answer at most (a page message is 4 kB)

__all__ = [
    "ChoiceItem",
    "Item",
    "LikertItem",
    "Questionnaire",
    "QuestionnaireUse",
    "SliderItem",
    "TextItem",
    "check_answer",
    "load_questionnaire",
    "questionnaire_names",
    "score_answers",
]


class _ItemBase(StrictModel):
    id: str = Field(pattern=ITEM_ID, description="item id, the answer's key ([A-Za-z0-9_-])")
    text: str = Field(min_length=1, max_length=600, description="the question or statement")
    hint: str = Field(default="", max_length=600, description="a line below the question")
    required: bool = Field(default=True, description="the participant must answer it")


class LikertItem(_ItemBase):
    """One of ``points`` ordered boxes; answer 1..points."""

    type: Literal["likert"]
    points: Annotated[int, Field(ge=2, le=11)] = Field(default=7, description="boxes, 2 to 11")
    labels: list[Annotated[str, Field(max_length=60)]] = Field(
        min_length=2, description="a label per point, or two: the ends"
    )
    reverse: bool = Field(default=False, description="reverse-keyed: scored points + 1 - v")

    @model_validator(mode="after")
    def _labels(self) -> LikertItem:
        if len(self.labels) not in (2, self.points):
            raise ValueError(
                f"labels must have 2 entries (the ends) or {self.points} (one per point),"
                f" got {len(self.labels)}"
            )
        return self


#: A slider's ends: finite numbers within +-1e9 (a JSON ``true`` is not a number here).
SliderEnd = Annotated[float, Field(ge=-1e9, le=1e9, strict=True, allow_inf_nan=False)]


class SliderItem(_ItemBase):
    """A visual-analogue scale: a number in [min, max] on a grid of ``step``."""

    type: Literal["slider"]
    # strict: ``"step": true`` is no step of 1; bounded: the grid's count stays computable
    min: SliderEnd = Field(default=0.0, description="the left end's value")
    max: SliderEnd = Field(default=100.0, description="the right end's value")
    step: Annotated[float, Field(gt=0, strict=True, allow_inf_nan=False)] = Field(
        default=1.0, description="grid of the answer"
    )
    low_label: str = Field(default="", max_length=60, description="the left end's anchor")
    high_label: str = Field(default="", max_length=60, description="the right end's anchor")
    reverse: bool = Field(default=False, description="reverse-keyed: scored min + max - v")

    @model_validator(mode="after")
    def _range(self) -> SliderItem:
        if self.max <= self.min:
            raise ValueError(f"max ({self.max:g}) must be greater than min ({self.min:g})")
        n = (self.max - self.min) / self.step
        if not math.isfinite(n) or n > 1000 or abs(n - round(n)) > 1e-9:
            raise ValueError(
                f"step ({self.step:g}) must divide max - min ({self.max - self.min:g})"
                " into at most 1000 steps"
            )
        return self


class ChoiceItem(_ItemBase):
    """One of ``options``; answer the option's text."""

    type: Literal["choice"]
    options: list[Annotated[str, Field(min_length=1, max_length=120)]] = Field(
        min_length=2, max_length=12, description="the options, 2 to 12"
    )

    @field_validator("options")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("options must be unique")
        return v


class TextItem(_ItemBase):
    """Free text."""

    type: Literal["text"]
    required: bool = Field(default=False, description="the participant must write something")
    max_length: Annotated[int, Field(ge=1, le=MAX_TEXT)] = Field(
        default=500, description=f"characters at most (up to {MAX_TEXT})"
    )


Item = Annotated[LikertItem | SliderItem | ChoiceItem | TextItem, Field(discriminator="type")]


class Questionnaire(StrictModel):
    """A questionnaire: its items in order and how they are scored."""

    name: str = Field(
        pattern=r"^[a-z0-9][a-z0-9-]{0,39}$",
        description="name: file names and the score's metric q_<name> ([a-z0-9-])",
    )
    title: str = Field(min_length=1, max_length=120, description="shown above every item")
    intro: str = Field(default="", max_length=2000, description="shown before the first item")
    source: str = Field(default="", description="the published scale it is (citation)")
    score: Literal["mean", "sum", "none"] = Field(
        default="mean", description="the score: mean or sum of the likert and slider answers"
    )
    score_label: str = Field(default="", description="what the score is, with its unit")
    items: list[Item] = Field(min_length=1, max_length=60, description="the items in order")

    @model_validator(mode="after")
    def _ids(self) -> Questionnaire:
        ids = [i.id for i in self.items]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"item ids must be unique, repeated: {dup}")
        if self.score != "none" and not any(i.type in ("likert", "slider") for i in self.items):
            raise ValueError(f'score "{self.score}" needs a likert or slider item (or "none")')
        return self

    @property
    def metric(self) -> str:
        """The score's column in ``trials.csv`` and ``stats.json``."""
        return "q_" + self.name.replace("-", "_")

    def item(self, item_id: str) -> Item:
        for i in self.items:
            if i.id == item_id:
                return i
        raise ConfigError(f"questionnaire {self.name}: no item {item_id!r}")


class QuestionnaireUse(StrictModel):
    """Where a questionnaire comes in a study: ``{ preset = "nasa-tlx", after = "condition" }``,
    or an inline ``[questionnaires.define]`` table (:class:`Questionnaire`)."""

    after: Literal["trial", "condition", "end"] = Field(
        default="condition",
        description=(
            "trial: after every measured trial; condition: after a condition's last trial;"
            " end: once, after the last trial"
        ),
    )
    preset: str | None = Field(
        default=None, description="a built-in questionnaire (nasa-tlx, trust-jian)"
    )
    define: Questionnaire | None = Field(default=None, description="an inline questionnaire")

    @field_validator("preset")
    @classmethod
    def _known(cls, v: str | None) -> str | None:
        if v is not None and v not in questionnaire_names():
            known = ", ".join(questionnaire_names())
            raise ValueError(f"unknown questionnaire preset {v!r}; known: {known}")
        return v

    @model_validator(mode="after")
    def _one(self) -> QuestionnaireUse:
        if (self.preset is None) == (self.define is None):
            raise ValueError("give either preset (a built-in name) or a [define] table")
        return self

    @property
    def questionnaire(self) -> Questionnaire:
        return self.define if self.define is not None else load_questionnaire(self.preset or "")


# --------------------------------------------------------------------------- answers
def check_answer(item: Item, value: Any) -> tuple[Any, str | None]:
    """The answer as stored, and None; or None and why it is refused. ``None`` or ``""``
    is no answer: refused for a required item."""
    if value is None or value == "":
        return (None, f"{item.id}: an answer is required") if item.required else (None, None)
    if isinstance(item, LikertItem):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= item.points:
            return None, f"{item.id}: expected a whole number 1 to {item.points}, got {value!r}"
        return value, None
    if isinstance(item, SliderItem):
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None, f"{item.id}: expected a number, got {value!r}"
        try:
            v = float(value)
        except OverflowError:  # an integer of 4000 digits
            return None, f"{item.id}: expected {item.min:g} to {item.max:g}, got a number too long"
        if not math.isfinite(v) or not item.min - 1e-9 <= v <= item.max + 1e-9:
            return None, f"{item.id}: expected {item.min:g} to {item.max:g}, got {value!r}"
        k = round((v - item.min) / item.step)
        return round(item.min + k * item.step, 9), None
    if isinstance(item, ChoiceItem):
        if value not in item.options:
            return None, f"{item.id}: {value!r} is none of the options"
        return value, None
    if not isinstance(value, str) or len(value) > item.max_length:
        return None, f"{item.id}: expected text of at most {item.max_length} characters"
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate: it could not be written to the file
        return None, f"{item.id}: the text is not valid Unicode (a lone surrogate)"
    text = value.strip()
    if not text and item.required:  # "   " is no answer
        return None, f"{item.id}: an answer is required"
    return text or None, None


def score_answers(q: Questionnaire, answers: dict[str, Any]) -> float | None:
    """The questionnaire's score from ``{item id: answer}``: the mean (or sum) of its likert
    and slider answers, reverse-keyed items mirrored; None if ``score="none"`` or none of
    them was answered. The raw NASA-TLX is the mean of its six 0-100 subscales."""
    if q.score == "none":
        return None
    vals = []
    for item in q.items:
        v = answers.get(item.id)
        if v is None or isinstance(item, ChoiceItem | TextItem):
            continue
        if isinstance(item, LikertItem):
            vals.append(item.points + 1 - v if item.reverse else float(v))
        elif isinstance(item, SliderItem):
            vals.append(item.min + item.max - v if item.reverse else float(v))
    if not vals:
        return None
    return float(sum(vals) / len(vals) if q.score == "mean" else sum(vals))


# --------------------------------------------------------------------------- presets
def questionnaire_names() -> list[str]:
    """Names of the built-in questionnaires."""
    folder = resources.files("hitl_app") / "presets" / QUESTIONNAIRE_PRESET_DIR
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


_CACHE: dict[str, Questionnaire] = {}


def load_questionnaire(name: str) -> Questionnaire:
    """A built-in questionnaire by name; :class:`ConfigError` naming every bad field."""
    if name in _CACHE:
        return _CACHE[name]
    if name not in questionnaire_names():
        known = ", ".join(questionnaire_names())
        raise ConfigError(f"unknown questionnaire {name!r}; known: {known}")
    res = resources.files("hitl_app") / "presets" / QUESTIONNAIRE_PRESET_DIR / f"{name}.toml"
    try:
        data = tomllib.loads(res.read_text())
        q = Questionnaire.model_validate(data)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"questionnaire preset {name}: not valid TOML: {err}") from None
    except ValidationError as err:
        raise ConfigError(format_validation(err, f"questionnaire preset {name}")) from None
    _CACHE[name] = q
    return q
