"""A questionnaire step in a real browser: the participant page fills in the NASA-TLX and a
short form with the mouse and the keyboard, and the answers are found in the study folder."""

from __future__ import annotations

import time

from conftest import wait_for
from test_browser_serve import ARTIFACTS, app, open_participant  # noqa: F401

from hitl_app.study.answers import read_answers
from hitl_app.study.runner import StudyRequest

STUDY = """
id = "qbrowser"
seed = 1
conditions = [{ name = "adaptive", mode = "adaptive" }]
[[blocks]]
scenario = "paper"
duration_s = 1.0
[practice]
trials = 0
[live]
countdown_s = 0
[[questionnaires]]
preset = "nasa-tlx"
after = "trial"
[[questionnaires]]
after = "end"
[questionnaires.define]
name = "last"
title = "Last questions"
[[questionnaires.define.items]]
id = "easy"
type = "likert"
text = "The task was easy."
points = 5
labels = ["Disagree", "Somewhat disagree", "Neither", "Somewhat agree", "Agree"]
[[questionnaires.define.items]]
id = "hand"
type = "choice"
text = "Which hand did you steer with?"
options = ["Left", "Right", "Both"]
[[questionnaires.define.items]]
id = "remark"
type = "text"
text = "Anything you would like to tell us?"
"""


def _phase(a):
    return a.conductor.state.phase


def test_the_participant_fills_in_the_questionnaires_and_the_answers_are_data(
    app,  # noqa: F811
    browser,  # noqa: F811
    tmp_path,
):
    study_file = tmp_path / "q.toml"
    study_file.write_text(STUDY)
    folder = app.sessions_dir / "qbrowser"
    ctx, page, _ = open_participant(browser, app)
    try:
        req = StudyRequest(study=str(study_file), participant="Q01", pilot=True, simulated=True)
        app.call(lambda: app.steps.assign(req))
        wait_for(lambda: app.steps.runner is not None, what="the assignment")
        app.call(lambda: app.steps.next(auto=True))
        wait_for(lambda: _phase(app) == "questionnaire", what="the TLX", timeout=30)
        nxt = page.locator("#q-next")
        nxt.wait_for(state="visible", timeout=10_000)
        assert page.locator(".q-progress").inner_text() == "Question 1 of 6"
        assert "Mental demand" in page.locator(".q-text").inner_text()
        assert nxt.is_disabled()  # a required item: no Next before an answer
        page.keyboard.press("Enter")  # nor by accident with the keyboard
        time.sleep(0.3)
        assert app.conductor.state.form.n == 1
        vas = page.locator(".q-vas")
        box = vas.bounding_box()
        vas.click(position={"x": box["width"] * 0.7, "y": box["height"] / 2})
        assert nxt.is_enabled()
        ARTIFACTS.joinpath("screens").mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "screens" / "questionnaire_tlx.png"))
        nxt.click()
        # the other five: three with the mouse, two with the keys (first arrow: the middle)
        for k, frac in ((2, 0.1), (3, 0.5), (4, 0.95)):
            wait_for(lambda k=k: app.conductor.state.form.n == k, what=f"item {k}")
            page.locator(".q-progress", has_text=f"Question {k} of 6").wait_for(timeout=5_000)
            assert nxt.is_disabled()
            box = vas.bounding_box()
            vas.click(position={"x": box["width"] * frac, "y": box["height"] / 2})
            nxt.click()
        for k in (5, 6):
            page.locator(".q-progress", has_text=f"Question {k} of 6").wait_for(timeout=5_000)
            vas.focus()
            page.keyboard.press("ArrowRight")
            page.keyboard.press("ArrowRight")
            page.keyboard.press("Enter")
        # the end: a likert by number key, a choice by click, a text typed
        form = lambda: app.conductor.state.form  # noqa: E731
        wait_for(lambda: form() is not None and form().title == "Last questions", what="the end")
        page.locator(".q-progress", has_text="Question 1 of 3").wait_for(timeout=5_000)
        assert nxt.is_disabled()
        page.keyboard.press("4")
        page.screenshot(path=str(ARTIFACTS / "screens" / "questionnaire_likert.png"))
        page.keyboard.press("Enter")
        page.locator(".q-progress", has_text="Question 2 of 3").wait_for(timeout=5_000)
        page.get_by_role("button", name="Both").click()
        nxt.click()
        page.locator(".q-progress", has_text="Question 3 of 3").wait_for(timeout=5_000)
        assert nxt.is_enabled() and nxt.inner_text() == "Finish"
        page.locator(".q-textbox").fill("  the road was long  ")
        nxt.click()
        wait_for(lambda: app.steps.runner.next_step() is None and not app.busy, what="the end")
        page.get_by_text("The study is over").wait_for(timeout=10_000)
    finally:
        ctx.close()
    files = sorted(folder.glob("*.answers.jsonl"))
    assert [f.name for f in files] == [
        "qbrowser_Q01_01_end-last.answers.jsonl",
        "qbrowser_Q01_01_trial-nasa-tlx.answers.jsonl",
    ]
    tlx, last = read_answers(files[1]), read_answers(files[0])
    assert tlx.completed and last.completed
    vals = tlx.end["answers"]
    assert list(vals) == ["mental", "physical", "temporal", "performance", "effort", "frustration"]
    # clicks at 70 %, 10 %, 50 %, 95 % of the line (to the grid of 5, a pixel's rounding)
    for key, want in (("mental", 70), ("physical", 10), ("temporal", 50), ("performance", 95)):
        assert abs(vals[key] - want) <= 5, (key, vals[key])
    assert vals["effort"] == vals["frustration"] == 55.0  # the first arrow: the middle; +5
    assert tlx.score == sum(vals.values()) / 6
    assert tlx.start["participant"] == "Q01" and tlx.start["condition"] == "adaptive"
    assert tlx.start["trial_number"] == 1 and tlx.start["study"] == "qbrowser"
    assert all(a["t_answered_s"] > a["t_shown_s"] > tlx.start["t_start_s"] - 1 for a in tlx.answers)
    assert last.end["answers"] == {"easy": 4, "hand": "Both", "remark": "the road was long"}
