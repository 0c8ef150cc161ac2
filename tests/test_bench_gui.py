"""``hitl-app bench --only gui --quick`` runs to its end (the CLI as a subprocess, a real
headless Chromium): its loop run, the input-to-screen latency and its stage budget.

Its figures are not checked against targets here (the machine that runs the tests may be
busy: timing targets are the bench's business); what is checked is that every part ran and
measured something, and that the renderer option is the bench's own list."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import need_browser

from hitl_app.bench.gui import RENDERERS, STAGES, renderer_args, stage_budget_ms
from hitl_app.cli import build_parser
from hitl_app.errors import HitlError

REPO = Path(__file__).resolve().parents[1]


def test_the_renderer_option_is_the_bench_s_list_and_an_unknown_one_is_one_line():
    bench = build_parser()._subparsers._group_actions[0].choices["bench"]
    choices = next(a.choices for a in bench._actions if a.dest == "renderer")
    assert tuple(choices) == tuple(RENDERERS)
    with pytest.raises(HitlError, match="unknown renderer 'opengl'; known: swiftshader"):
        renderer_args("opengl")


@pytest.mark.browser  # the bench starts Chromium itself
def test_the_gui_bench_runs_in_its_quick_form():
    need_browser()  # skips without Chromium, fails on CI
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "hitl_app", "bench", "--only", "gui", "--quick", "--json"],
        capture_output=True, text=True, timeout=1200, cwd=REPO, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads(proc.stdout)["gui"]
    names = [r["name"] for r in rows]
    # the quick form's one loop run: the session in its own process, as serve runs it
    assert [n for n in names if n.startswith("gui jitter")] == [
        n for n in names if n.startswith("gui jitter, own process, browsers on the same CPUs")
    ]
    assert any(n.startswith("gui jitter, own process") for n in names)
    for device in ("gamepad", "keyboard"):
        assert any(f"{device} -> drawn tip" in n for n in names)
        for stage in STAGES:  # every stage of the budget, for both devices
            hits = [r for r in rows if f"{device} input {stage} (p95" in r["name"]]
            assert len(hits) == 1, (device, stage, names)
            assert hits[0]["repeats"] >= 3 and math.isfinite(hits[0]["p50_ms"])
    # the stages add up in order: each median later than the one before
    for device in ("gamepad", "keyboard"):
        p50 = [next(r["p50_ms"] for r in rows if f"{device} input {s} (p95" in r["name"])
               for s in STAGES]  # fmt: skip
        assert p50 == sorted(p50), p50
    own = [r for r in rows if "the page's own p95 (log)" in r["name"]]
    assert len(own) == 2 and all(math.isfinite(r["p50_ms"]) for r in own)


def test_the_update_sent_is_the_tick_s_that_took_the_input_in_not_the_drawn_one():
    """An input taken in at tick 10 and drawn with tick 30 (the page drew nothing between):
    its update left with tick 10, 5 ms after the input, not with tick 30's, 805 ms after."""
    wall = 1000.0  # time.time() - perf_counter, s
    t_in = (wall + 2.000) * 1e3  # the input's change, page wall ms
    samples = np.array([[7, 30, t_in, t_in + 1, t_in + 810, t_in + 830]])
    arrivals = {7: 2.002}  # perf_counter, s
    waits = {7: 1.0}  # arrival to the tick's read, ms
    sent_at = {10: 2.005, 30: 2.805}
    got = stage_budget_ms(samples, arrivals, waits, sent_at, wall, took={7: 10})
    assert got["-> update sent"][0] == pytest.approx(5.0, abs=1e-6)
    assert got["-> update received"][0] == pytest.approx(810.0)  # where the time went
    old = stage_budget_ms(samples, arrivals, waits, sent_at, wall)  # keyed by the drawn tick
    assert old["-> update sent"][0] == pytest.approx(805.0, abs=1e-6)
