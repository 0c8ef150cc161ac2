"""What a fixed design can get for the arrow keys: the oracle in hindsight and in expectation.

The robustness grid's oracle for the ``keyboard`` participant is the best fixed automation
*in hindsight* of the run's own remnant (:func:`hitl_app.sim.oracle.oracle_plan`). With on/off
keys J_g after the change is a matter of the remnant's realisation and of the keys' timing,
so that oracle overstates what any design chosen before the fact can get. Per seed this
module gives J_g after the change, relative to the fixed automation's, in the run itself
(the same track, participant and remnant):

- ``hindsight``: the grid's oracle (optional: a search of some 120 simulated minutes);
- ``expected``: the best fixed design *in expectation*, the oracle's search averaged over
  ``realisations`` realisations of the remnant of its own (``oracle_plan(realisations=R)``),
  with the participant's true law: what a design against a perfectly known participant gets;
- ``nudged``: the fixed design with its gain raised by ``nudge`` for 10 s (30-40 s), well
  before the change, then the fixed design again: how much a run's J_g after the change
  moves when nothing but the trajectory before it changed.

Deterministic; a few seconds of CPU per seed and design (a pure-Python simulation a tick).
"""

from __future__ import annotations

import copy

import numpy as np

from hitl_app.sim.controller import SharedController
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.oracle import _Stretch, oracle_plan
from hitl_app.sim.plant import VehicleManipulator
from hitl_app.sim.robustness import CELLS, cell_config
from hitl_app.sim.track import build_track

__all__ = ["format_keys_oracles", "keys_oracles"]


def keys_oracles(
    seeds: list[int],
    *,
    cell: str = "keyboard",
    realisations: int = 4,
    max_evaluations: int = 40,
    hindsight: bool = False,
    nudge: float = 0.1,
) -> list[dict]:
    """One row per seed: J_g after the (first) change for the fixed design and the ratios
    ``expected``, ``nudged`` (and ``hindsight``) to it (module docstring)."""
    chosen = next(c for c in CELLS if c.name == cell)
    return [
        _row(cell_config(chosen, seed), realisations, max_evaluations, hindsight, nudge)
        for seed in seeds
    ]


def _row(cfg, realisations: int, max_evaluations: int, hindsight: bool, nudge: float) -> dict:
    """:func:`keys_oracles`' row of one seed's session config."""
    seed = cfg.seed
    off = SharedController(cfg).initial
    track = build_track(cfg.scenario, seed)
    sim = _Stretch(cfg, track)
    g = cfg.game.matrices()
    k0 = int(round(cfg.human.schedule[0].t_s / cfg.dt))

    def start():
        h = SimulatedHuman(
            cfg.human, g["A"], g["B"][0], g["B"][1], dt=cfg.dt, seed=seed, keys=cfg.input
        )
        return h, VehicleManipulator.from_config(cfg).reset(seed=seed)

    human, x = start()
    _, human, x = sim.run(human, x, 0, k0, off.K_a, off.q_a)

    def after(design):
        return sim.run(copy.deepcopy(human), x, k0, sim.ticks, design.K_a, design.q_a)[0]

    J_fixed = after(off)
    row = {"seed": seed, "J_g_fixed": J_fixed}
    plan = oracle_plan(
        cfg, off, track=track, realisations=realisations, max_evaluations=max_evaluations
    )
    row["expected"] = after(plan[0].design) / J_fixed
    row["expected_predicted"] = plan[0].J_g / plan[0].J_g_offline
    if hindsight:
        plan = oracle_plan(cfg, off, track=track)
        row["hindsight"] = after(plan[0].design) / J_fixed
    # the nudge: (1 + nudge) K_a over 30-40 s, the fixed design before and after
    h, z = start()
    a, b = int(round(30.0 / cfg.dt)), int(round(40.0 / cfg.dt))
    _, h, z = sim.run(h, z, 0, a, off.K_a, off.q_a)
    _, h, z = sim.run(h, z, a, b, (1.0 + nudge) * off.K_a, off.q_a)
    _, h, z = sim.run(h, z, b, k0, off.K_a, off.q_a)
    row["nudged"] = sim.run(h, z, k0, sim.ticks, off.K_a, off.q_a)[0] / J_fixed
    return row


def format_keys_oracles(rows: list[dict]) -> str:
    """A markdown table of :func:`keys_oracles`' rows, with the median and the worst."""
    cols = [c for c in ("hindsight", "expected", "expected_predicted", "nudged") if c in rows[0]]
    head = {
        "hindsight": "oracle in hindsight / fixed",
        "expected": "best in expectation / fixed, in the run",
        "expected_predicted": "the same, as its search predicted",
        "nudged": "fixed, nudged before the change / fixed",
    }
    out = ["| seed | J_g after, fixed | " + " | ".join(head[c] for c in cols) + " |"]
    out.append("|---" * (len(cols) + 2) + "|")
    for r in rows:
        out.append(
            f"| {r['seed']} | {r['J_g_fixed']:.2f} | "
            + " | ".join(f"{r[c]:.3f}" for c in cols)
            + " |"
        )
    med = " | ".join(f"{np.median([r[c] for r in rows]):.3f}" for c in cols)
    worst = " | ".join(f"{max(r[c] for r in rows):.3f}" for c in cols)
    out.append(f"| median | {np.median([r['J_g_fixed'] for r in rows]):.2f} | {med} |")
    out.append(f"| worst (highest) | | {worst} |")
    return "\n".join(out)
