"""A questionnaire step on serve's conductor, without a browser: shown item by item,
answers checked and stored at once, abort and resume, auto-advance."""

from __future__ import annotations

import asyncio

from test_serve_conductor import UNIT_STUDY, idle, make, running, until

from hitl_app.serve.state import WAITING_SCREEN, Phase
from hitl_app.serve.study_steps import StudySteps
from hitl_app.study.answers import read_answers
from hitl_app.study.protocol import scan_study
from hitl_app.study.runner import StudyRequest

Q_STUDY = (
    UNIT_STUDY
    + """
[[questionnaires]]
after = "condition"
[questionnaires.define]
name = "ease"
title = "About the trial"
[[questionnaires.define.items]]
id = "easy"
type = "likert"
text = "The task was easy."
points = 5
labels = ["Disagree", "Somewhat disagree", "Neutral", "Somewhat agree", "Agree"]
[[questionnaires.define.items]]
id = "load"
type = "slider"
text = "Workload"
step = 5
[[questionnaires.define.items]]
id = "note"
type = "text"
text = "Anything else?"
"""
)  # steps: practice, trial (adaptive), ease, break, trial (fixed), ease


def setup(tmp_path):
    path = tmp_path / "q.toml"
    path.write_text(Q_STUDY)
    c, host, presence = make(tmp_path / "sessions")
    return c, host, StudySteps(c, advance_delay_s=0.0), str(path)


def test_a_questionnaire_step_stores_each_answer_and_completes(tmp_path):
    async def day() -> None:
        c, host, steps, path = setup(tmp_path)
        steps.assign(StudyRequest(study=path, participant="P1"))
        await until(lambda: steps.runner is not None, "the assignment")
        steps.next(auto=True)
        (await running(c, 1, host)).finish()  # practice
        (await running(c, 2, host)).finish()  # trial 1 (adaptive): the questionnaire follows
        await until(lambda: c.state.phase == Phase.QUESTIONNAIRE, "the questionnaire")
        assert c.busy and c.state.screen == ("questionnaire", "", None)
        f = c.state.form
        assert (f.n, f.count, f.item["id"], f.item["type"]) == (1, 3, "easy", "likert")
        assert f.title == "About the trial" and f.error == ""
        file = steps.form.log.path
        assert file.name == "unit_P1_02_condition-ease.answers.jsonl"
        c.page_answer(f.step, "easy", None)  # a required item left empty: refused, stays
        assert c.state.form.error == "easy: an answer is required" and c.state.form.n == 1
        c.page_answer(f.step, "easy", 9)
        assert "1 to 5" in c.state.form.error
        c.page_answer(f.step + 1, "easy", 4)  # another step's answer: ignored
        assert c.state.form.n == 1
        c.page_answer(f.step, "easy", 4)
        assert c.state.form.n == 2 and c.state.form.error == ""
        assert [a["value"] for a in read_answers(file).answers] == [4]  # on disk at once
        c.page_answer(f.step, "load", 62.4)
        c.page_answer(f.step, "note", "")  # optional: left out
        await until(lambda: len(host.opened) == 3, "the advance past the questionnaire")
        e = read_answers(file)
        assert e.completed and e.end["answers"] == {"easy": 4, "load": 60.0, "note": None}
        assert e.score == 32.0  # mean of the likert (4) and the slider (60)
        assert e.start["condition"] == "adaptive" and e.start["trial_number"] == 2
        assert c.state.form is None
        state = scan_study(steps.runner.study, steps.runner.folder)
        assert state.answered_steps("P1") == {2}
        assert "About the trial · after adaptive · done" in steps.runner.markdown()

    asyncio.run(day())


def test_an_aborted_questionnaire_is_asked_again_into_a_new_file(tmp_path):
    async def day() -> None:
        c, host, steps, path = setup(tmp_path)
        steps.assign(StudyRequest(study=path, participant="P1"))
        await until(lambda: steps.runner is not None, "the assignment")
        steps.next()
        (await running(c, 1, host)).finish()
        await idle(c)
        steps.next()
        (await running(c, 2, host)).finish()
        await idle(c)
        steps.next()
        assert c.state.phase == Phase.QUESTIONNAIRE
        first = steps.form.log.path
        c.page_answer(c.state.form.step, "easy", 2)
        steps.abort()
        assert not c.busy and c.state.screen == WAITING_SCREEN and c.state.form is None
        assert read_answers(first).end["reason"] == "aborted by the experimenter"
        # a restart of serve, then Assign / resume: the questionnaire is next again
        steps.assign(StudyRequest(study=path, participant="P1"))
        await until(lambda: steps.runner.plan.resumed, "the resume")
        nxt = steps.runner.next_step()
        assert nxt.kind == "questionnaire" and steps.runner.status(nxt) == "redo"
        steps.next()
        assert steps.form.log.path.name == "unit_P1_02_condition-ease-2.answers.jsonl"
        assert [a["value"] for a in read_answers(first).answers] == [2]  # kept as it was

    asyncio.run(day())
