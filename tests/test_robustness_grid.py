"""The robustness grid's rows and figures: the participants of issue 22 as rows, J_g after
the change beside the RMSE, the worst seed and a bootstrap interval of the median share.

The grid itself (ten seeds a cell, 120 s runs) is ``hitl-app bench --only robust``; these
tests run a short cell.
"""

from __future__ import annotations

import numpy as np
import pytest

from hitl_app.cli import _seed_list
from hitl_app.config import apply_overrides, load_preset
from hitl_app.errors import ConfigError, HitlError
from hitl_app.sim.robustness import (
    CELLS,
    NEW_CELLS,
    Cell,
    CellResult,
    bootstrap_ci,
    cell_config,
    format_table,
    run_cell,
    summarize_cells,
)
from hitl_app.sim.run import incurred_global_cost, run_headless

SHORT = ("scenario.duration_s=30", 'human.schedule=[{"t_s": 15.0, "Q_h": [0.5, 0.2, 0.2]}]')


def test_the_grid_has_the_new_participants_as_rows():
    names = {c.name for c in CELLS}
    for name in (
        "tracker k=2",
        "tracker k=4",
        "crossover",
        "crossover, end stop",
        "dead band 0.05 m",
        "heavy remnant",
        "keyboard",
        "drift 50 -> 0.5",
        "opposite 0.5 -> 50",
    ):
        assert name in names
    assert set(NEW_CELLS) <= names and "ideal" not in NEW_CELLS
    by = {c.name: c for c in CELLS}
    h = cell_config(by["tracker k=4"], 3).human
    assert (h.law, h.tracker_gain, h.reaction_delay_s) == ("tracker", 4.0, 0.25)
    assert cell_config(by["crossover, end stop"], 0).human.u_max == 1.0
    h = cell_config(by["heavy remnant"], 0).human
    assert (h.noise_std, h.noise_corr_s, h.reaction_delay_s) == (0.06, 0.5, 0.3)
    (ramp,) = cell_config(by["drift 50 -> 0.5"], 0).human.schedule
    assert (ramp.t_s, ramp.ramp_s, ramp.Q_h[0]) == (60.0, 60.0, 0.5)
    cfg = cell_config(by["opposite 0.5 -> 50"], 0)
    assert cfg.human.Q_h[0] == 0.5 and cfg.human.schedule[0].Q_h[0] == 50.0
    assert cfg.controller.design_Q_h is None  # the design assumes the participant's 0.5


def test_a_cell_gives_J_g_after_the_change_and_the_vehicles_excursion():
    r = run_cell(Cell("tracker short", "tracker", SHORT), 1000)
    assert set(r.J_g) == {"fixed", "adaptive", "oracle"}
    # the best fixed automation for the tracker's law beats the offline design after the change
    assert r.J_g["oracle"] < 0.9 * r.J_g["fixed"], r
    assert r.oracle_J_g_gain > 0.1
    assert r.J_g_ratio <= 1.02, r  # no harm
    assert 0 < r.max_abs_d_v["adaptive"] < 1.75 and r.off_road_s["adaptive"] == 0.0


def _result(seed, fixed, adaptive, oracle):
    J = {"fixed": fixed, "adaptive": adaptive, "oracle": oracle}
    return CellResult("tracker k=2", seed, dict(J), J, 0, 3, {"not_identifiable": 3})


def test_the_summary_has_median_worst_seed_and_a_bootstrap_interval():
    rs = [_result(s, 10.0, 10.0 - g, 8.0) for s, g in enumerate([0.4, 1.0, 1.2, 1.6, -0.1])]
    (row,) = summarize_cells(rs)
    shares = [0.2, 0.5, 0.6, 0.8, -0.05]
    assert row["J_g_share_of_oracle"] == pytest.approx(np.median(shares))
    assert row["J_g_share_of_oracle_worst"] == pytest.approx(-0.05)
    assert row["J_g_adaptive_over_fixed_worst"] == pytest.approx(1.01)
    assert row["oracle_J_g_gain"] == pytest.approx(0.2)
    lo, hi = row["J_g_share_ci95"]
    assert -0.05 <= lo <= 0.5 <= hi <= 0.8
    assert row["no_harm_J_g"] and row["half_of_oracle_J_g"]  # a target_share cell
    assert row["reasons"] == {"not_identifiable": 15}
    table = format_table([row])
    assert "J_g after" in table and "[" in table and "tracker k=2" in table
    # the same seeds resample the same way
    assert bootstrap_ci(shares) == bootstrap_ci(shares)
    assert np.isnan(bootstrap_ci([0.3])[0])


def test_the_bench_takes_its_seeds():
    assert _seed_list("0-3,1000") == [0, 1, 2, 3, 1000]
    with pytest.raises(HitlError, match="--seeds"):
        _seed_list("a-b")


# a drift of the participant's cost, short: Q_h,1 from 50 to 0.5 over 5 s from 15 s on
RAMP = (
    "scenario.duration_s=22",
    'human.schedule=[{"t_s": 15.0, "Q_h": [0.5, 0.2, 0.2], "ramp_s": 5.0}]',
)


@pytest.mark.slow  # three runs and a search: 5 s
def test_the_lag_free_oracle_re_designs_along_a_ramp_and_the_searched_one_knows_it_ahead():
    """``controller.oracle_search=false``: the oracle re-designs at once for the true cost at
    every tick the ramp moves it, the lag-free ideal of identification; the default searched
    oracle is one fixed design for the whole ramp, chosen knowing where it ends."""
    base = cell_config(Cell("drift short", "typical", RAMP), 1000)
    lag_free = run_headless(apply_overrides(base, ["controller.oracle_search=false"]), "oracle")
    searched = run_headless(base, "oracle")
    fixed = run_headless(base, "fixed")
    J = {
        name: incurred_global_cost(run, since=15.0)
        for name, run in (("lag-free", lag_free), ("searched", searched), ("fixed", fixed))
    }
    ramp_ticks = int(round(5.0 / base.dt))
    designs = [a for a in lag_free.adaptations if a.accepted]
    assert len(designs) >= ramp_ticks - 1, len(designs)  # one a tick of the ramp
    assert all(15.0 <= a.t <= 20.0 + base.dt for a in designs)
    assert len([a for a in searched.adaptations if a.accepted]) == 1  # one fixed design
    print({k: round(v, 4) for k, v in J.items()})
    # the search starts at the fixed design; the lag-free one is no bound on J_g incurred
    # (here, over the 7 s after a 5 s ramp, it ends above fixed: 6.99 against 6.94); over
    # the grid's drift it gains 2.5 % in median (docs/results/robustness.md)
    assert J["searched"] <= J["fixed"]


def test_a_lag_free_oracle_for_a_participant_with_no_cost_is_one_line():
    cfg = load_preset("paper")
    for why in (["human.law=tracker"], ["human.dead_band_m=0.05"]):
        with pytest.raises(ConfigError, match="has none") as err:
            apply_overrides(cfg, [*why, "controller.oracle_search=false"])
        assert "\n" not in str(err.value)
