"""The linear mixed model of the study summary recovers known condition and learning effects."""

from __future__ import annotations

import numpy as np
import pytest

from hitl_app.study.mixed import mixed_model
from hitl_app.study.summary import format_stats, paired_stats

CONDITION = -0.030  # adaptive - fixed, m
LEARNING = -0.020  # per condition block, m
SD_PARTICIPANT, SD_TRIAL = 0.050, 0.010


def hand_made(n_participants=16, reps=3, *, seed=7, orders=None, simulated=False):
    """Trial rows as read_trials gives them: every participant does ``reps`` trials of each
    condition, in the order AB or BA (alternating), with a random intercept, the condition
    effect, the learning effect per block and trial noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_participants):
        pid = f"P{i + 1:02d}"
        order = (orders or [("adaptive", "fixed"), ("fixed", "adaptive")])[i % 2]
        u = rng.normal(0.0, SD_PARTICIPANT)
        for pos, cond in enumerate(order):
            for _rep in range(reps):
                y = 0.20 + u + CONDITION * (cond == "adaptive") + LEARNING * pos
                rows.append(
                    {
                        "participant": pid,
                        "participant_index": i,
                        "condition": cond,
                        "mode": cond,
                        "order_position": str(pos),
                        "practice": False,
                        "pilot": False,
                        "simulated": simulated,
                        "crashed": False,
                        "end_reason": "completed",
                        "rmse_m": y + rng.normal(0.0, SD_TRIAL),
                        "J_g": 100.0 + 50 * u + rng.normal(0.0, 1.0),
                    }
                )
    return rows


def test_the_model_recovers_the_condition_and_the_learning_effect():
    rows = hand_made()
    mm = mixed_model(rows, "rmse_m", compare=("adaptive", "fixed"))
    assert mm["fitted"] and mm["converged"] and mm["warnings"] == [] and mm["n_trials"] == 96
    assert mm["n_participants"] == 16 and mm["method"] == "REML"
    c, p = mm["condition"], mm["period"]
    # standard errors about 0.01 * sqrt(4 / 96) = 0.002: recovered within 0.005
    assert c["effect"] == pytest.approx(CONDITION, abs=0.005)
    assert p["effect"] == pytest.approx(LEARNING, abs=0.005)
    assert c["ci95"][0] < CONDITION < c["ci95"][1] and c["p"] < 1e-6
    assert p["ci95"][0] < LEARNING < p["ci95"][1] and p["p"] < 1e-6
    assert 0.0015 < c["se"] < 0.003 and c["difference"] == "adaptive - fixed"
    assert mm["participant_sd"] == pytest.approx(SD_PARTICIPANT, rel=0.5)
    assert mm["residual_sd"] == pytest.approx(SD_TRIAL, rel=0.25)
    # a balanced design: the condition and period estimates are those of least squares with
    # a fixed effect per participant (another algorithm, the same numbers)
    pids = sorted({r["participant"] for r in rows})
    X = np.array(
        [
            [r["condition"] == "adaptive", float(r["order_position"])]
            + [r["participant"] == q for q in pids]
            for r in rows
        ],
        float,
    )
    beta = np.linalg.lstsq(X, [r["rmse_m"] for r in rows], rcond=None)[0]
    assert c["effect"] == pytest.approx(beta[0], abs=1e-6)
    assert p["effect"] == pytest.approx(beta[1], abs=1e-6)
    # J_g has no condition or period effect: its CI covers 0 and the p is not small
    j = mixed_model(rows, "J_g", compare=("adaptive", "fixed"))
    assert j["condition"]["ci95"][0] < 0 < j["condition"]["ci95"][1]
    assert j["condition"]["p"] > 0.01


def test_a_confounded_period_is_left_out_and_too_few_participants_give_no_model():
    same_order = hand_made(8, 2, orders=[("adaptive", "fixed")] * 2)
    mm = mixed_model(same_order, "rmse_m", compare=("adaptive", "fixed"))
    assert mm["fitted"] and mm["period"] is None
    assert "confounded" in mm["notes"][0]
    # the condition effect then carries the learning: CONDITION - LEARNING
    assert mm["condition"]["effect"] == pytest.approx(CONDITION - LEARNING, abs=0.006)
    one = [r for r in hand_made(4, 1) if r["participant"] == "P01"]
    none = mixed_model(one, "rmse_m", compare=("adaptive", "fixed"))
    assert not none["fitted"] and "needs two" in none["notes"][0]


def test_paired_tests_stay_with_notes_on_unequal_trials_and_simulated_participants():
    rows = hand_made(6, 2, simulated=True)
    drop = next(i for i, r in enumerate(rows) if r["participant"] == "P03")
    del rows[drop]  # P03 has one trial of its first condition, the others two
    st = paired_stats(rows, compare=("adaptive", "fixed"))
    assert st["metrics"]["rmse_m"]["n"] == 6 and st["metrics"]["rmse_m"]["t_test_p"] is not None
    assert st["trials_per_participant"]["P03"] in ({"adaptive": 1, "fixed": 2},
                                                   {"adaptive": 2, "fixed": 1})  # fmt: skip
    assert any("trials per participant are unequal" in n for n in st["notes"])
    assert st["simulated_participants"] == 6
    note = st["metrics"]["rmse_m"]["power_note"]
    assert note.startswith("the participants were simulated (6 of 6)")
    st["metrics"]["rmse_m"]["mixed_model"] = mixed_model(
        rows, "rmse_m", compare=("adaptive", "fixed")
    )
    text = format_stats(st)
    assert "mixed model (23 trials, 6 participants): condition adaptive - fixed" in text
    assert "(the participants were simulated (6 of 6)" in text
    assert "note: trials per participant are unequal" in text
    people = paired_stats(hand_made(6, 2), compare=("adaptive", "fixed"))
    assert people["metrics"]["rmse_m"]["power_note"] is None and people["notes"] == []
