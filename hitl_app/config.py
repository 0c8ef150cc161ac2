"""Typed configuration: one pydantic tree, validated on load, dumped into every session log.

Every layer above ``hitl_app.games`` reads its settings from here. Presets are TOML files in
``hitl_app/presets/`` (data, not code paths); ``load_preset`` and ``load_config`` return a
validated :class:`SessionConfig`, and ``apply_overrides`` applies ``KEY=VALUE`` settings such
as ``controller.forgetting=0.99`` with the same validation.

Units: seconds, metres, radians, as in the rest of the package; every field says its unit.
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from hitl_app import files
from hitl_app.errors import ConfigError

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]

# --------------------------------------------------------------------------- the vocabularies
#: How the automation's gain is found (``controller.mode``, a study condition's ``mode``).
ControllerMode = Literal["adaptive", "fixed", "oracle"]
CONTROLLER_MODES: tuple[str, ...] = get_args(ControllerMode)
#: Modes that design with the participant's true cost: only a simulated participant has one.
NEEDS_TRUE_COST: frozenset[str] = frozenset({"oracle"})
#: The modes a person can be served in (``serve --condition``, the console's dropdown).
PERSON_MODES: tuple[str, ...] = tuple(m for m in CONTROLLER_MODES if m not in NEEDS_TRUE_COST)
#: The order modes are shown in (tables, figures): the baseline first.
MODE_ORDER: tuple[str, ...] = ("fixed", *(m for m in CONTROLLER_MODES if m != "fixed"))

#: Where the participant's input comes from (``input.device``).
InputDevice = Literal["slider", "gamepad", "keyboard", "simulated"]
INPUT_DEVICES: tuple[str, ...] = get_args(InputDevice)
SIMULATED_DEVICE = "simulated"  # the simulated participant, no person
#: The devices a person steers with (``serve --device``, the console, the input hub).
PERSON_DEVICES: tuple[str, ...] = tuple(d for d in INPUT_DEVICES if d != SIMULATED_DEVICE)


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are immutable, and no
    number is NaN or infinite (a run would die at tick 0, leaving a log replay refuses)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


#: Bounds a session can keep: the loop holds 25 Hz with a wide margin (compute p99 about
#: 5 ms when adapting every tick), 100 Hz is the most asked of it; four hours a run.
MAX_RATE_HZ = 100.0
MIN_RATE_HZ = 1.0
MAX_DURATION_S = 4 * 3600.0
#: Seeds are stored as 64-bit integers (the logs' tables): 0 to 2**63 - 1.
MAX_SEED = 2**63 - 1
MAX_LAPS = 100
MAX_SPEED_MPS = 50.0


# --------------------------------------------------------------------------- the game
class GameConfig(StrictModel):
    """The linear error-frame model and the global objective (paper section 4).

    ``x' = A x + B_h u_h + B_a u_a``; states ``[d_m, d_v, psi]`` (see ``hitl_app.sim.plant``).
    """

    A: list[list[float]] = Field(
        default=[[-0.1, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0, 0.0, 0.0]],
        description="system matrix A (n x n), 1/s",
    )
    B_h: list[float] = Field(default=[0.85, 0.0, 0.0], description="human input column B_h (n)")
    B_a: list[float] = Field(
        default=[1.95, 0.0, 1.25], description="automation input column B_a (n)"
    )
    Q_g: list[float] = Field(
        default=[35.0, 1.0, 3.0], description="diagonal of the global state weight Q_g"
    )
    R_g: list[PositiveFloat] = Field(
        default=[1.0, 1.0], description="global input weights (human, automation)"
    )
    x0: list[float] | None = Field(
        default=[0.5, 1.0, 0.1],
        description=(
            "initial state whose cost the design minimises: J_g = x0' P_g x0 (X0 = x0 x0');"
            " null for the expected cost over x0 ~ N(0, I) (X0 = I)"
        ),
    )

    @model_validator(mode="after")
    def _shapes(self) -> GameConfig:
        n = len(self.A)
        if n == 0 or any(len(row) != n for row in self.A):
            raise ValueError(f"A must be square, got rows of lengths {[len(r) for r in self.A]}")
        for name in ("B_h", "B_a", "Q_g"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} must have {n} entries, got {len(getattr(self, name))}")
        if self.x0 is not None and len(self.x0) != n:
            raise ValueError(f"x0 must have {n} entries, got {len(self.x0)}")
        if len(self.R_g) != 2:
            raise ValueError(f"R_g must have 2 entries (human, automation), got {len(self.R_g)}")
        if any(q < 0 for q in self.Q_g):
            raise ValueError("Q_g must be non-negative")
        return self

    @property
    def n(self) -> int:
        return len(self.A)

    def matrices(self) -> dict[str, np.ndarray]:
        """The game as arrays: A, B (list [B_h, B_a] of n x 1), Q_g, R_g (list), X0."""
        n = self.n
        X0 = np.eye(n) if self.x0 is None else np.outer(self.x0, self.x0)
        return {
            "A": np.array(self.A, dtype=float),
            "B": [np.array(self.B_h, float).reshape(n, 1), np.array(self.B_a, float).reshape(n, 1)],
            "Q_g": np.diag(self.Q_g),
            "R_g": [np.array([[self.R_g[0]]]), np.array([[self.R_g[1]]])],
            "X0": X0,
        }


# --------------------------------------------------------------------------- the human
class CostChange(StrictModel):
    """From ``t_s`` on, the simulated participant's state weight is ``diag(Q_h)`` (an LQ
    player) or its tracking gain is ``tracker_gain`` (a tracker); with ``ramp_s`` the change is
    linear over that time (the cost's entries, or the gain) instead of a step."""

    t_s: NonNegFloat = Field(description="time of the change (its start, with ramp_s), s")
    Q_h: list[NonNegFloat] | None = Field(
        default=None, description="new diagonal of Q_h (an LQ player's cost); null: unchanged"
    )
    tracker_gain: PositiveFloat | None = Field(
        default=None, description="new gain of a tracker (human.law = 'tracker'); null: unchanged"
    )
    ramp_s: NonNegFloat = Field(
        default=0.0,
        description=(
            "the change goes linearly from the value before to the new one over this time, s"
            " (a drift); 0: a step at t_s"
        ),
    )

    @model_validator(mode="after")
    def _something(self) -> CostChange:
        if self.Q_h is None and self.tracker_gain is None:
            raise ValueError("a schedule entry changes Q_h or tracker_gain; it has neither")
        return self


HumanLaw = Literal["lq", "tracker"]
HUMAN_LAWS: tuple[str, ...] = get_args(HumanLaw)


class HumanConfig(StrictModel):
    """The simulated participant: an optimal LQ player with a cost schedule and motor noise,
    or a tracker who corrects the tip's deviation through a gain, a lead-lag and a delay
    (``law``); delay, neuromuscular lag, remnant, dead band and device apply to either."""

    law: HumanLaw = Field(
        default="lq",
        description=(
            "lq: the feedback Nash strategy of its cost Q_h against the automation's (the"
            " paper's player); tracker: u_h = tracker_gain (1 + tracker_lead_s s) /"
            " (1 + tracker_lag_s s) e^(-reaction_delay_s s) (-d_m), the manual-control"
            " literature's compensatory operator (it has no cost: Q_h changes do not move it)"
        ),
    )
    tracker_gain: PositiveFloat = Field(
        default=2.0,
        description="a tracker's gain on -d_m (input units per m; > 0 corrects towards the target)",
    )
    tracker_lead_s: NonNegFloat = Field(
        default=0.0, description="a tracker's lead time constant T_L, s (0: none)"
    )
    tracker_lag_s: NonNegFloat = Field(
        default=0.0, description="a tracker's lag time constant T_I, s (0: none)"
    )
    dead_band_m: NonNegFloat = Field(
        default=0.0,
        description=(
            "no input (nor remnant) while the |d_m| the participant sees (reaction_delay_s"
            " late) is below this, m; any law; 0: none"
        ),
    )

    Q_h: list[NonNegFloat] = Field(default=[50.0, 0.2, 0.2], description="diagonal of Q_h")
    R_hh: PositiveFloat = Field(default=1.0, description="weight of the human's own input")
    schedule: list[CostChange] = Field(
        default=[CostChange(t_s=60.0, Q_h=[0.5, 0.2, 0.2])],
        description="changes of the human's cost over the run",
    )
    noise_std: NonNegFloat = Field(
        default=0.01,
        description=(
            "std of the motor noise added to u_h (input units); it limits how fast the RLS"
            " estimate settles: see the README's excitation table"
        ),
    )
    noise_corr_s: NonNegFloat = Field(
        default=0.0,
        description="correlation time of the motor noise (first-order), s; 0 for white noise",
    )
    reaction_delay_s: NonNegFloat = Field(
        default=0.0, description="delay between the state and the human's reaction, s"
    )
    u_max: PositiveFloat | None = Field(
        default=None,
        description=(
            "the device's end stop: u_h saturates at +-u_max (input units; the slider's full"
            " deflection is 1.0); null for none"
        ),
    )
    lag_s: NonNegFloat = Field(
        default=0.0,
        description=(
            "neuromuscular lag: time constant of the first-order filter between the"
            " participant's command and the device, s (about 0.1 s: McRuer & Jex 1967)"
        ),
    )
    device: Literal["continuous", "keyboard"] = Field(
        default="continuous",
        description=(
            "continuous: a stick or slider (saturating at u_max); keyboard: on/off arrow keys,"
            " pressed while the wanted input exceeds keyboard_threshold, with the live"
            " keyboard's ramp (input.keyboard_step, keyboard_rise_per_s, keyboard_fall_per_s)"
        ),
    )
    keyboard_threshold: NonNegFloat = Field(
        default=0.15,
        description="a keyboard participant holds a key while |wanted u_h| exceeds this",
    )
    model: str = Field(
        default="ideal",
        description="name of the participant model these settings came from (for the record)",
    )

    @field_validator("schedule")
    @classmethod
    def _sorted(cls, v: list[CostChange]) -> list[CostChange]:
        times = [c.t_s for c in v]
        if times != sorted(times):
            raise ValueError(f"schedule must be sorted by t_s, got {times}")
        for a, b in zip(v, v[1:], strict=False):
            if a.t_s + a.ramp_s > b.t_s:
                raise ValueError(
                    f"schedule: the ramp from t_s = {a.t_s:g} s ends at {a.t_s + a.ramp_s:g} s,"
                    f" after the next change starts ({b.t_s:g} s)"
                )
        return v

    @model_validator(mode="after")
    def _law(self) -> HumanConfig:
        if self.law != "tracker":
            for i, c in enumerate(self.schedule):
                if c.tracker_gain is not None:
                    raise ValueError(
                        f"schedule[{i}].tracker_gain: the participant's law is {self.law!r},"
                        " not 'tracker' (an LQ player changes Q_h)"
                    )
        return self


# --------------------------------------------------------------------------- the controller
class ControllerConfig(StrictModel):
    """The adaptive shared controller: estimate -> identify -> design -> stability guard."""

    mode: ControllerMode = Field(
        default="adaptive",
        description=(
            "adaptive: estimate and re-design online; fixed: the offline design for the"
            " initial human (the paper's non-adaptive case); oracle: instant re-design with"
            " the true human cost (simulation only)"
        ),
    )
    forgetting: float = Field(
        default=0.985, gt=0.5, le=1.0, description="RLS forgetting factor lambda_f"
    )
    adaptation_period_s: PositiveFloat = Field(
        default=1.0, description="time between adaptations, s (one tick at the least)"
    )
    design_Q_h: list[NonNegFloat] | None = Field(
        default=None,
        description=(
            "diagonal of the human cost the offline design assumes (the fixed mode's gain and"
            " the adaptive mode's start); null: human.Q_h. A study sets it to the population's"
            " cost, so that a simulated participant's own cost is not handed to the automation"
        ),
    )
    oracle_search: bool | None = Field(
        default=None,
        description=(
            "the oracle mode's design (simulation only). null: the best fixed design for the"
            " participant's known law after each change, searched on the track, for a"
            " tracker, a dead band, the keys or a ramped change; for an LQ player's steps, the"
            " re-design at once with the true cost. false: that re-design at once for every"
            " LQ player, also along a ramp (every tick it moves): the lag-free ideal of"
            " identification, where the searched fixed design knows the whole ramp in"
            " advance (docs/results/robustness.md, the drift against a lag-free oracle; no"
            " bound on J_g incurred). true: the search, also for steps"
        ),
    )
    estimate_K_a: bool = Field(
        default=False,
        description=(
            "estimate the automation's gain by RLS too (as the paper does); by default the"
            " automation uses the gain it applies, which it knows exactly"
        ),
    )
    rls_initial_covariance: PositiveFloat = Field(
        default=100.0, description="initial RLS covariance P0 = c I"
    )
    rls_max_trace: PositiveFloat = Field(
        default=1e4, description="bound on trace of the RLS covariance (anti-windup)"
    )
    rls_min_excitation: NonNegFloat = Field(
        default=1e-8, description="skip RLS updates with |x|^2 below this (state units^2)"
    )
    stability_margin: NonNegFloat = Field(
        default=0.05,
        description=(
            "a new gain is applied only if max Re eig(A - B_h K_h_hat - B_a K_a) <= -margin, 1/s"
        ),
    )
    min_identifiability: NonNegFloat = Field(
        default=1e-4, description="identifications with a smaller identifiability are rejected"
    )
    max_identification_residual: PositiveFloat = Field(
        default=0.05,
        description=(
            "identifications whose gain condition leaves a larger relative residual are"
            " rejected: the estimated gain is the Nash gain of no admissible cost (1;"
            " consistent gains leave about 1e-12, gains caught mid-change 0.2)"
        ),
    )
    max_weight: PositiveFloat = Field(
        default=1e4,
        description=(
            "identified weights above this are implausible (the estimate and the automation's"
            " gain do not fit together) and the adaptation is rejected"
        ),
    )
    design_tolerance: PositiveFloat = Field(
        default=1e-4,
        description=(
            "online designs stop when |dJ_g/d log q| <= this * J_g; the identified cost is"
            " uncertain by far more (the offline design uses 1e-7)"
        ),
    )
    design_max_iterations: Annotated[int, Field(ge=1)] = Field(
        default=6,
        description=(
            "bound on the BFGS iterations of one online design (the adaptation's work is"
            " bounded): a design that reaches it is checked as it stands, and the next"
            " adaptation's search goes on from it"
        ),
    )
    max_delay_s: NonNegFloat = Field(
        default=0.4,
        description=(
            "the participant's reaction delay is estimated among 0 .. this, s (a bank of RLS"
            " estimators on the delayed state); 0: the paper's estimator, no delay"
        ),
    )
    lag_candidates_s: list[NonNegFloat] = Field(
        default=[0.0, 0.05, 0.1, 0.2],
        min_length=1,
        description=(
            "time constants of the participant's neuromuscular lag the estimator tries, s"
            " (one RLS estimator per lag and delay); [0]: no lag"
        ),
    )
    remnant_corr_candidates_s: list[NonNegFloat] = Field(
        default=[0.0, 0.2, 0.5],
        min_length=1,
        description=(
            "correlation times of the participant's remnant the estimator tries, s (each"
            " prewhitens the regression: a coloured remnant biases plain least squares); [0]:"
            " white"
        ),
    )
    delay_selection_forgetting: float = Field(
        default=0.998,
        gt=0.5,
        le=1.0,
        description="forgetting factor of the prediction errors that choose the delay",
    )
    change_threshold: Annotated[float, Field(gt=1.0)] | None = Field(
        default=10.0,
        description=(
            "restart the estimate (every member's covariance grows by the initial one) when"
            " the mean square of what it leaves unexplained of u_h, over change_window_s,"
            " exceeds this multiple of its long-run mean (1): the participant changed, and"
            " the samples since then, not the minutes before, should decide the estimate;"
            " null: never (the gain is followed only as fast as forgetting allows)"
        ),
    )
    change_window_s: PositiveFloat = Field(
        default=0.25, description="time constant of that short mean square, s"
    )
    change_refractory_s: NonNegFloat = Field(
        default=2.0, description="no second restart within this time of one, s"
    )
    change_hold_s: NonNegFloat = Field(
        default=2.0,
        description=(
            "after a restart of the estimate (a change of the participant), no design for"
            " this long, s (code unsettled): the first seconds' estimate mixes the participant"
            " before and after the change, and a cost identified from it can be far off; 0:"
            " designs at once"
        ),
    )
    change_undoes_cost_designs: bool = Field(
        default=True,
        description=(
            "at the first adaptation after a restart of the estimate (within change_hold_s),"
            " the cost designs in force, made for the participant before the change, are"
            " undone: the last law or model design before them, else the offline design,"
            " comes back (code fallback); a law or model design in force stays"
        ),
    )
    min_fit: Annotated[float, Field(le=1.0)] = Field(
        default=0.9,
        description=(
            "adapt only while the estimate explains at least this share of the mean square of"
            " u_h (1), over the delay selection's window (about 20 s: a change of the"
            " participant's gain lowers it only briefly); below it the participant is not an"
            " LQ player the automation can identify (on/off keys: 0.6-0.8)"
        ),
    )
    fallback_after_s: NonNegFloat = Field(
        default=10.0,
        description=(
            "the offline design is restored once the participant has not been explained this"
            " long, s: every adaptation since rejected for its fit or its identification (a"
            " short spell, as right after a change of the participant's cost, only pauses"
            " the adaptation)"
        ),
    )
    confidence_sigma: NonNegFloat = Field(
        default=1.0,
        description=(
            "half-width of the estimate's confidence set, in standard deviations: the"
            " stability guard holds at every vertex, and the predicted improvement of J_g"
            " must exceed its spread over them; 0: the point estimate only"
        ),
    )
    require_improvement: bool = Field(
        default=True,
        description=(
            "adapt only when the predicted improvement of J_g exceeds its spread over the"
            " confidence set; false: the paper's guard (stability only)"
        ),
    )
    improvement_measure: Literal["track", "x0"] = Field(
        default="track",
        description=(
            "what the improvement test predicts, for the identified participant's response"
            " to the gain in force and to the new design: 'track', J_g incurred over one pass"
            " of the scenario's track (the loop with the participant's estimated delay and"
            " lag, driven by the track's reference steps and curvature, in periodic steady"
            " state: what a trial incurs); 'x0', the design's own criterion x0' P_g x0 (or"
            " its expectation), which can fall while the cost on the track rises (Q_g x 0.3)"
        ),
    )
    tracking_tolerance: NonNegFloat | None = Field(
        default=0.005,
        description=(
            "with improvement_measure 'track': a design whose J_g is not predicted to improve"
            " is still taken when it lowers the participant's tracking error (the mean square"
            " of d_m over one pass of the track) by more than that error's spread over the"
            " confidence set, and J_g on the track rises by at most this fraction at every"
            " vertex (1: J_g may double); null: J_g alone decides"
        ),
    )
    tracking_min_fall: NonNegFloat = Field(
        default=0.01,
        description=(
            "the smallest relative fall of the tracking error that the tracking error's test"
            " takes a design for (smaller falls are no reason to change the automation)"
        ),
    )
    rival_tolerance: NonNegFloat | None = Field(
        default=0.15,
        description=(
            "the guard's rival models of the participant: the estimator's other delays and"
            " lags whose prediction error over the selection's window is within this share of"
            " the least (1: twice as large), and whose gain lies outside the estimate's"
            " confidence set; a cost-route design is taken only if J_g on the track does not"
            " rise for any rival either (the rival's equilibrium answer, with its delay and"
            " lag); null: the selected model alone. (A heavy coloured remnant left the true"
            " lag 7 % and 12.5 % behind a wrong one; a clean linear player's lie 100 times off"
            " and more)"
        ),
    )
    max_rivals: Annotated[int, Field(ge=0)] = Field(
        default=2, description="the most rival models the guard checks, the closest first"
    )
    rival_identification: bool = Field(
        default=True,
        description=(
            "when no cost explains the model in force (not identifiable, inconsistent,"
            " implausible), the cost route tries the rival models (rival_tolerance) in turn:"
            " the first that a cost explains takes the estimate's place, its own delay, lag"
            " and covariance, and the model in force becomes one of its rivals for the guard"
            " (a heavy coloured remnant or a drift leaves a lag of 0.2 s 2 % ahead of the true"
            " 0.1 s, with twice the gain, which no cost explains); false: the model in force"
            " alone"
        ),
    )
    follow_response: bool = Field(
        default=True,
        description=(
            "when a cost-route design is taken in, move the estimate K_h_hat by the"
            " participant's predicted change of gain (their equilibrium response to the new"
            " design minus the one to the gain in force, for the identified cost): an LQ"
            " player re-equilibrates at once, and the estimate would otherwise relearn each"
            " accepted change from the samples, seconds late; false: it does"
        ),
    )
    follow_response_max: PositiveFloat = Field(
        default=0.15,
        description=(
            "follow_response moves the estimate only by a predicted change of at most this"
            " share of |K_h_hat| (1): a larger one comes from a cost identified from an"
            " estimate that is off, and would move it further off"
        ),
    )
    law_route: bool = Field(
        default=True,
        description=(
            "when no cost explains the participant (the identification fails, or the fit is"
            " below min_fit but at least law_min_fit), design against the participant's"
            " estimated law itself: the automation's best response, for some Q_a, to K_h_hat"
            " held fixed with its estimated delay and lag, the one that minimises J_g on the"
            " track, under the same guard; false: such a participant gets no adaptation"
        ),
    )
    law_after_s: NonNegFloat = Field(
        default=6.0,
        description=(
            "the law route is taken once no cost has explained the participant for this long,"
            " s (an LQ player caught mid-change or between reference steps is unexplained"
            " for a few seconds, and re-equilibrates against a new design instead of holding"
            " its law: at 3 s the law route's designs moved the ideal player's gain and its"
            " estimate settled 30 s after the change instead of 10-12 s)"
        ),
    )
    law_after_cost: bool = Field(
        default=True,
        description=(
            "open the law route also for a participant a cost has explained earlier in the"
            " session (false: such a participant is taken for an LQ player, who answers a law"
            " design instead of holding its law). True: a crossover operator, whom a cost"
            " explains now and then, keeps 91 % of the oracle's J_g improvement instead of"
            " 60 % (fresh seeds 9700-9709, docs/results/robustness.md), where no cell of the"
            " grid ended above 1.02 x fixed; false closed the route for good once a cost had"
            " explained the participant (before the rival models, true let a drifting LQ"
            " player end 2.7 % above fixed at one seed of ten)"
        ),
    )
    law_min_fit: Annotated[float, Field(le=1.0)] = Field(
        default=0.9,
        description=(
            "the law route's least sustained fit: below min_fit the estimated gain is the"
            " participant's quasi-linear describing function (the least-squares linear law,"
            " the rest remnant: on/off keys, a dead band), whose confidence set widens with"
            " that remnant; below this the participant is not explained at all"
        ),
    )
    law_max_iterations: Annotated[int, Field(ge=1)] = Field(
        default=2,
        description=(
            "BFGS iterations of one law-route design (each four J_g evaluations on the track);"
            " the next adaptation's search goes on from it"
        ),
    )
    model_route: bool = Field(
        default=True,
        description=(
            "when no linear law explains the participant (poor_fit), estimate a law with a"
            " dead band (gain, band, delay, lag) from the last model_window_s of samples and,"
            " where it explains them, step the automation's gain along J_g of a simulated"
            " pass of the track with that participant, under its own guard"
            " (hitl_app.sim.model_route); false: such a participant gets no adaptation"
        ),
    )
    model_window_s: PositiveFloat = Field(
        default=20.0, description="the samples the model route's estimate is fitted on, s"
    )
    model_min_fit: Annotated[float, Field(le=1.0)] = Field(
        default=0.85,
        description=(
            "the model route designs only when the law with a dead band explains at least"
            " this share of the mean square of u_h (and clearly more than a linear law)"
        ),
    )
    model_max_step: PositiveFloat = Field(
        default=0.3,
        description=(
            "the model route's largest change of an entry of K_a at one adaptation, relative"
            " to the entry (at least 0.2)"
        ),
    )
    model_realisations: Annotated[int, Field(ge=1)] = Field(
        default=4,
        description=(
            "realisations of the participant's estimated remnant the model route's guard"
            " simulates: the predicted fall of J_g must exceed its spread over them"
        ),
    )
    keys_period_s: PositiveFloat = Field(
        default=10.0,
        description=(
            "on the arrow keys (a poor fit), the model route fits a relay law through the"
            " keyboard's ramp and tries a design against it this often, s"
            " (hitl_app.sim.key_route)"
        ),
    )
    keys_design: bool = Field(
        default=False,
        description=(
            "on the arrow keys, the model route may change the gain when its guard passes"
            " (true), or only fits the relay law and logs its prediction (false: a change of"
            " the gain, even one undone before the participant's change, moves J_g after it"
            " by -8 % to +13 % at a seed; docs/results/robustness.md)"
        ),
    )
    keys_realisations: Annotated[int, Field(ge=2)] = Field(
        default=8,
        description=(
            "realisations of the key-presser's estimated remnant the keys' design averages"
            " over and its guard checks: the predicted fall of J_g must exceed its spread"
        ),
    )
    max_log_step: PositiveFloat | None = Field(
        default=1.0,
        description=(
            "trust region: the largest change of ln q_a (any entry) at one adaptation; a"
            " design further away is taken this far along the way; null: any"
        ),
    )
    max_gain_step: PositiveFloat | None = Field(
        default=None, description="largest change of |K_a| accepted at one adaptation; null: any"
    )
    u_a_max: PositiveFloat | None = Field(
        default=None, description="saturation of the automation's input; null for none"
    )


# --------------------------------------------------------------------------- the scenario
class RoadSegment(StrictModel):
    """A piece of the road centre line: constant curvature, or a linear change (clothoid)."""

    length_m: PositiveFloat = Field(description="arc length of the segment, m")
    curvature: float = Field(default=0.0, description="curvature at the segment start, 1/m")
    curvature_end: float | None = Field(
        default=None, description="curvature at the segment end (clothoid), 1/m; null: constant"
    )


class ReferenceEvent(StrictModel):
    """A change of the manipulator reference's lateral offset from the road centre."""

    s_m: NonNegFloat = Field(description="arc length where the change starts, m")
    offset_m: float = Field(description="the reference offset after the change, m")
    transition_m: NonNegFloat = Field(
        default=0.0, description="length over which it blends in (0: a sudden change), m"
    )


class ScenarioConfig(StrictModel):
    """A track in world coordinates: the road (the vehicle's reference) and the manipulator
    reference beside it (a road-side edge to follow)."""

    name: str = Field(default="paper", description="scenario name")
    duration_s: Annotated[float, Field(gt=0, le=MAX_DURATION_S)] = Field(
        default=120.0, description="length of a run, s (at most 4 h)"
    )
    laps: Annotated[int, Field(ge=1, le=MAX_LAPS)] = Field(
        default=2, description="times the track is driven within duration_s"
    )
    speed_mps: Annotated[float, Field(gt=0, le=MAX_SPEED_MPS)] = Field(
        default=0.9,
        description="vehicle speed, m/s; the model's A[1][2] (lateral rate per heading error)",
    )
    road: list[RoadSegment] = Field(min_length=1, description="segments of the road centre line")
    reference: list[ReferenceEvent] = Field(
        default=[], description="changes of the manipulator reference offset, by arc length"
    )
    initial_offset_m: float = Field(
        default=1.5, description="manipulator reference offset at s = 0, m (left of the road)"
    )
    road_width_m: PositiveFloat = Field(default=3.5, description="road width, m")
    curvature_noise: NonNegFloat = Field(
        default=0.0, description="std of seeded random curvature added per segment, 1/m"
    )
    offset_noise_m: NonNegFloat = Field(
        default=0.0, description="std of seeded random jitter of every reference offset, m"
    )


# --------------------------------------------------------------------------- the input device
class InputConfig(StrictModel):
    """How a device's reading becomes u_h: dead zone, scaling, clamping, staleness."""

    device: InputDevice = Field(default="slider", description="the participant's input device")
    dead_zone: NonNegFloat = Field(
        default=0.0, description="readings with |value| below this count as 0 (device units)"
    )
    gain: PositiveFloat = Field(default=1.0, description="u_h per device unit")
    u_max: PositiveFloat = Field(default=5.0, description="u_h is clamped to [-u_max, u_max]")
    full_scale: PositiveFloat = Field(
        default=1.0, description="the device's full deflection (device units)"
    )
    stale_after_s: PositiveFloat | None = Field(
        default=None,
        description=(
            "a reading older than this counts as neutral, s; null: hold the last reading"
            " (right for a slider, which sends only while dragged; about 0.2 s for a gamepad)"
        ),
    )
    slider_spring: bool = Field(
        default=True,
        description=(
            "the participant page's slider springs back to 0 when released (as the paper's"
            " joystick); false: it keeps its value"
        ),
    )
    keyboard_step: PositiveFloat = Field(
        default=1.0,
        description=(
            "the keyboard's full scale: u_h that a held arrow key ramps to (input units; the"
            " slider's full deflection gives gain * full_scale)"
        ),
    )
    keyboard_rise_per_s: PositiveFloat = Field(
        default=2.0,
        description=(
            "rate at which a held arrow key drives u_h towards the full scale, input units/s"
            " (hitl_app.sim.devices.keyboard_ramp)"
        ),
    )
    keyboard_fall_per_s: PositiveFloat = Field(
        default=4.0,
        description="rate at which u_h returns to 0 after the key is released, input units/s",
    )


class LiveConfig(StrictModel):
    """Settings of a live (real-time) session."""

    pause_grace_s: NonNegFloat = Field(
        default=2.0,
        description="the participant's page may be away this long before the session pauses, s",
    )
    adaptation: Literal["auto", "inline", "worker"] = Field(
        default="auto",
        description=(
            "where an adaptation runs: inline in the tick, in a worker thread (its gain applied"
            " at a later tick, recorded), or auto: inline while it fits half a tick"
        ),
    )
    countdown_s: NonNegFloat = Field(default=3.0, description="countdown before a trial, s")
    realtime_priority: Annotated[int, Field(ge=1, le=99)] | None = Field(
        default=10,
        description=(
            "SCHED_FIFO priority asked for the loop's thread while a session runs (Linux, as"
            " root or with CAP_SYS_NICE); the session logs whether it was granted; null: never"
            " ask. It keeps a browser or the GUI threads on the same CPUs from delaying ticks"
        ),
    )
    blas_threads: Annotated[int, Field(ge=1, le=256)] | None = Field(
        default=1,
        description=(
            "BLAS/LAPACK threads in the session's process (threadpoolctl); null: the library's"
            " default (a thread per core, which waits for busy cores: 100x slower under load)"
        ),
    )
    cpu_split: bool = Field(
        default=False,
        description=(
            "with two or more CPUs, run the loop's thread on the last one and the session's"
            " other threads (log writer, adaptation worker) on the others; no privilege needed"
        ),
    )


# --------------------------------------------------------------------------- a session
class SessionConfig(StrictModel):
    """Everything a session (simulated or live) needs; dumped into its log."""

    rate_hz: Annotated[float, Field(ge=MIN_RATE_HZ, le=MAX_RATE_HZ)] = Field(
        default=25.0, description="loop and discretisation rate, Hz (1 to 100: what the loop keeps)"
    )
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] = Field(
        default=0, description="seed of every random draw (0 to 2**63 - 1)"
    )
    game: GameConfig = GameConfig()
    human: HumanConfig = HumanConfig()
    controller: ControllerConfig = ControllerConfig()
    input: InputConfig = InputConfig()
    live: LiveConfig = LiveConfig()
    scenario: ScenarioConfig

    @model_validator(mode="after")
    def _oracle_has_a_cost(self) -> SessionConfig:
        h = self.human
        if self.controller.oracle_search is False and (
            h.law != "lq" or h.dead_band_m > 0 or h.device == "keyboard"
        ):
            raise ValueError(
                "controller.oracle_search=false re-designs for the participant's true cost, and"
                " this participant has none (a tracker, a dead band or the keys): use null"
            )
        return self

    @model_validator(mode="after")
    def _dimensions(self) -> SessionConfig:
        n = self.game.n
        for name, v in (
            ("human.Q_h", self.human.Q_h),
            ("controller.design_Q_h", self.controller.design_Q_h),
            *((f"human.schedule[{i}].Q_h", c.Q_h) for i, c in enumerate(self.human.schedule)),
        ):
            if v is not None and len(v) != n:
                raise ValueError(f"{name} must have {n} entries (one per state), got {len(v)}")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


# --------------------------------------------------------------------------- loading
def format_validation(err: ValidationError, source: str) -> str:
    """A pydantic error as one line per bad field, ``SOURCE: a.b.c: what is wrong`` (the one
    formatter of the session config, study files and sweep files; pydantic's own
    ``Value error, `` prefix left out)."""
    lines = []
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        lines.append(f"{source}: {path}: {msg}")
    return "\n".join(lines)


def validate_config(data: dict[str, Any], *, source: str = "config") -> SessionConfig:
    """Validate a plain dict; raise :class:`ConfigError` whose message names every bad field."""
    try:
        return SessionConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation(err, source)) from None
    except RecursionError as err:
        raise ConfigError(f"{source}: {beyond_reason(err)}") from None


def preset_names() -> list[str]:
    """Names of the built-in presets (the TOML files shipped in ``hitl_app/presets``)."""
    files = resources.files("hitl_app") / "presets"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def beyond_reason(err: BaseException) -> str:
    """Why a value could not even be parsed: nested too deeply, or a number too long."""
    if isinstance(err, RecursionError):
        return "nested too deeply to be read (a config is a few levels deep)"
    if isinstance(err, OverflowError) or "digits" in str(err):
        return "a number too long to be read"
    return f"cannot be read: {str(err)[:120]}"


def _read_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from None
    except (RecursionError, ValueError, OverflowError) as err:
        raise ConfigError(f"{source}: {beyond_reason(err)}") from None


def read_json(text: str, source: str) -> Any:
    """JSON text as data; :class:`ConfigError` (one line) when it is not valid, nested
    beyond reason or holds a number too long to convert."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{source}: not valid JSON: {err}") from None
    except (RecursionError, ValueError, OverflowError) as err:
        raise ConfigError(f"{source}: {beyond_reason(err)}") from None


def load_preset(name: str) -> SessionConfig:
    """The built-in preset ``name`` (``paper``, ``smooth``, ``steps``, ``mixed``, ...)."""
    if name not in preset_names():
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(preset_names())}")
    text = (resources.files("hitl_app") / "presets" / f"{name}.toml").read_text()
    return validate_config(_read_toml(text, f"preset {name}"), source=f"preset {name}")


def read_text(p: Path) -> str:
    """A config file's text; :class:`ConfigError` (one line) when it cannot be read as text."""
    try:  # a regular file of a bounded size only (a FIFO would block, /dev/zero never end)
        return files.read_text(p, limit=files.MAX_CONFIG_BYTES, what="a config file")
    except files.BadFile as err:
        raise ConfigError(str(err)) from None
    except OSError as err:
        raise ConfigError(f"{files.shown(p)}: cannot be read: {err.strerror or err}") from None


def load_config(path: str | Path) -> SessionConfig:
    """A session config from a TOML or JSON file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such config file")
    text = read_text(p)
    if p.suffix == ".json":
        data = read_json(text, files.shown(p))
    else:
        data = _read_toml(text, str(p))
    return validate_config(data, source=str(p))


def participant_model_names() -> list[str]:
    """Names of the built-in participant models (``hitl_app/presets/participants/*.toml``)."""
    files = resources.files("hitl_app") / "presets" / "participants"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def participant_model(name: str) -> dict[str, Any]:
    """The settings of the built-in participant model ``name``: :class:`HumanConfig` fields
    other than the cost (``Q_h``, ``R_hh``, ``schedule``), which stay the scenario's."""
    if name not in participant_model_names():
        raise ConfigError(
            f"unknown participant model {name!r}; known: {', '.join(participant_model_names())}"
        )
    text = (resources.files("hitl_app") / "presets" / "participants" / f"{name}.toml").read_text()
    data = _read_toml(text, f"participant model {name}")
    for key in ("Q_h", "R_hh", "schedule"):
        if key in data:
            raise ConfigError(f"participant model {name}: {key} belongs to the scenario, not here")
    data["model"] = name
    return data


def with_participant_model(config: SessionConfig, name: str) -> SessionConfig:
    """``config`` with its simulated participant replaced by the model ``name`` (its cost and
    cost schedule kept)."""
    human = config.human.model_dump(mode="json")
    keep = {k: human[k] for k in ("Q_h", "R_hh", "schedule")}
    fresh = HumanConfig().model_dump(mode="json") | participant_model(name) | keep
    data = config.model_dump(mode="json")
    data["human"] = fresh
    return validate_config(data, source=f"participant model {name}")


def apply_overrides(config: SessionConfig, overrides: list[str]) -> SessionConfig:
    """Apply ``KEY=VALUE`` overrides (dotted keys, VALUE parsed as JSON, else a string)."""
    data = config.model_dump(mode="json")
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        except (RecursionError, ValueError) as err:  # 100,000 brackets, 5,000 digits
            raise ConfigError(f"override {key.strip()[:80]!r}: {beyond_reason(err)}") from None
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"override {item!r}: no setting {key!r}")
            node = node[part]
        if not isinstance(node, dict) or parts[-1] not in node:
            raise ConfigError(f"override {item!r}: no setting {key!r}")
        node[parts[-1]] = value
    return validate_config(data, source="override")
