"""``replay --set``: the what-if's own RMSE and J_g beside the logged ones."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hitl_app.config import load_preset
from hitl_app.session.logged_run import log_run
from hitl_app.session.replay import replay_session

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("whatif")
    cfg = load_preset("paper")
    return {mode: log_run(cfg, mode, folder, study="w")[1] for mode in ("fixed", "adaptive")}


def test_a_whatif_that_changes_nothing_gives_the_logged_figures(logs):
    s = replay_session(logs["fixed"], ["controller.forgetting=0.999"]).summary()
    assert s["whatif"]["rmse"] == pytest.approx(s["rmse"], rel=1e-9)
    assert s["whatif"]["J_g"] == pytest.approx(s["J_g"], rel=1e-9)


def test_the_adaptive_log_replayed_as_fixed_comes_close_to_the_fixed_run(logs):
    """The same simulated participant run fixed: the what-if's figures are within 3 % of
    that run's (the participant model is their estimated gain), and away from the logged."""
    fixed = replay_session(logs["fixed"]).summary()
    s = replay_session(logs["adaptive"], ["controller.mode=fixed"]).summary()
    wi = s["whatif"]
    assert wi["rmse"] == pytest.approx(fixed["rmse"], rel=0.03)
    assert wi["J_g"] == pytest.approx(fixed["J_g"], rel=0.03)
    assert abs(wi["rmse"] - s["rmse"]) > 0.1 * s["rmse"]  # the logged adaptive one is lower
    out = subprocess.run(
        [sys.executable, "-m", "hitl_app", "replay", str(logs["adaptive"]),
         "--set", "controller.mode=fixed"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    line = next(x for x in out.stdout.splitlines() if "what-if (controller.mode=fixed)" in x)
    assert f"RMSE d_m = {wi['rmse']:.4g} m" in line and f"(logged: {s['rmse']:.4g} m" in line
