"""Questionnaires as study steps: definitions, checks, scores, the answers file, resume."""

from __future__ import annotations

import json
import tomllib

import pytest

from hitl_app.errors import ConfigError
from hitl_app.study.answers import AnswerLog, FormRun, read_answers
from hitl_app.study.config import validate_study
from hitl_app.study.protocol import assign_participant, build_steps, scan_study
from hitl_app.study.questionnaire import (
    Questionnaire,
    check_answer,
    load_questionnaire,
    questionnaire_names,
    score_answers,
)

STUDY = """
id = "qs"
conditions = [{ name = "adaptive", mode = "adaptive" }, { name = "fixed", mode = "fixed" }]
[[blocks]]
trials = 2
duration_s = 3
[practice]
trials = 1
[breaks]
duration_s = 5
[[questionnaires]]
preset = "nasa-tlx"
after = "trial"
[[questionnaires]]
preset = "trust-jian"
after = "condition"
[[questionnaires]]
after = "end"
[questionnaires.define]
name = "ease"
title = "One more thing"
score = "none"
items = [{ id = "pick", type = "choice", text = "Easier?", options = ["first", "second"] },
         { id = "why", type = "text", text = "Why?" }]
"""


def study():
    return validate_study(tomllib.loads(STUDY))


def test_presets_are_the_published_scales():
    assert questionnaire_names() == ["nasa-tlx", "trust-jian"]
    tlx = load_questionnaire("nasa-tlx")
    assert [i.id for i in tlx.items] == [
        "mental", "physical", "temporal", "performance", "effort", "frustration",
    ]  # fmt: skip
    assert all((i.min, i.max, i.step) == (0, 100, 5) for i in tlx.items)
    assert tlx.item("performance").low_label == "Perfect"
    assert tlx.item("performance").high_label == "Failure"
    # raw TLX: the unweighted mean of the six subscales
    ans = dict(zip([i.id for i in tlx.items], [10, 20, 30, 40, 50, 90], strict=True))
    assert score_answers(tlx, ans) == pytest.approx(40.0)
    jian = load_questionnaire("trust-jian")
    assert len(jian.items) == 12 and all(i.points == 7 for i in jian.items)
    assert [i.reverse for i in jian.items] == [True] * 5 + [False] * 7
    # full trust: distrust items at 1, trust items at 7 -> 7; the reverse -> 1
    assert score_answers(jian, {i.id: 1 if i.reverse else 7 for i in jian.items}) == 7.0
    assert score_answers(jian, {i.id: 7 if i.reverse else 1 for i in jian.items}) == 1.0
    assert jian.metric == "q_trust_jian" and tlx.metric == "q_nasa_tlx"


def test_answers_are_checked_per_type():
    tlx = load_questionnaire("nasa-tlx")
    s = tlx.item("mental")
    assert check_answer(s, 42) == (40.0, None)  # on the grid of 5
    assert check_answer(s, 101)[1] == "mental: expected 0 to 100, got 101"
    assert check_answer(s, None)[1] == "mental: an answer is required"
    assert check_answer(s, True)[1] is not None and check_answer(s, "50")[1] is not None
    lik = load_questionnaire("trust-jian").item("trust")
    assert check_answer(lik, 7) == (7, None)
    assert check_answer(lik, 8)[1] == "trust: expected a whole number 1 to 7, got 8"
    assert check_answer(lik, 3.5)[1] is not None
    q = study().questionnaires[2].questionnaire
    assert check_answer(q.item("pick"), "second") == ("second", None)
    assert check_answer(q.item("pick"), "third")[1] == "pick: 'third' is none of the options"
    assert check_answer(q.item("why"), "") == (None, None)  # free text is optional by default
    assert check_answer(q.item("why"), "x" * 501)[1] is not None


def test_bad_definitions_name_their_field(tmp_path, capsys):
    from hitl_app.cli import main

    bad = STUDY.replace('options = ["first", "second"]', 'options = ["first"]').replace(
        'preset = "trust-jian"', 'preset = "trust-nobody"'
    )
    bad += '\n[[questionnaires]]\nafter = "block"\npreset = "nasa-tlx"\n'
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    assert main(["config", "check", str(p)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert any("questionnaires.1.preset: unknown questionnaire preset" in e for e in err)
    assert any("questionnaires.2.define.items.0.choice.options: List should have at least 2" in e
               for e in err)  # fmt: skip
    assert any("questionnaires.3.after: Input should be 'trial', 'condition' or 'end'" in e
               for e in err)  # fmt: skip
    with pytest.raises(ValueError, match="labels must have 2 entries"):
        Questionnaire.model_validate(
            {
                "name": "x",
                "title": "X",
                "items": [
                    {
                        "id": "a",
                        "type": "likert",
                        "text": "?",
                        "points": 5,
                        "labels": ["a", "b", "c"],
                    }
                ],
            }  # fmt: skip
        )
    good = tmp_path / "good.toml"
    good.write_text(STUDY)
    assert main(["config", "check", str(good)]) == 0


def test_steps_place_the_questionnaires():
    st = study()
    steps = build_steps(st, ["adaptive", "fixed"])
    kinds = [(s.kind, s.after, s.condition, s.number) for s in steps]
    assert kinds == [
        ("practice", None, "adaptive", 1),
        ("trial", None, "adaptive", 2),
        ("questionnaire", "trial", "adaptive", 2),
        ("trial", None, "adaptive", 3),
        ("questionnaire", "trial", "adaptive", 3),
        ("questionnaire", "condition", "adaptive", 3),
        ("break", None, None, 0),
        ("trial", None, "fixed", 4),
        ("questionnaire", "trial", "fixed", 4),
        ("trial", None, "fixed", 5),
        ("questionnaire", "trial", "fixed", 5),
        ("questionnaire", "condition", "fixed", 5),
        ("questionnaire", "end", None, 5),
    ]
    assert steps[5].questionnaire.name == "trust-jian"
    assert steps[5].answers_stem == "03_condition-trust-jian"


def _answer_all(form: FormRun, value) -> None:
    while not form.done:
        assert form.give(form.item.id, value(form.item)), form.error


def test_answers_file_resume_and_never_overwritten(tmp_path):
    st = study()
    plan = assign_participant(st, tmp_path, "P1")
    step = plan.steps[2]
    q = step.questionnaire
    log = AnswerLog.create(tmp_path, stem=step.answers_stem, ids=plan.answer_ids(step),
                           questionnaire=q)  # fmt: skip
    form = FormRun(q, log, step.index)
    assert not form.give("physical", 50)  # not the item shown
    assert not form.give("mental", None) and form.error == "mental: an answer is required"
    assert form.give("mental", 70)
    form.abort("aborted by the experimenter")  # half answered: asked again
    # no trial logs yet, so the folder has no participant; the answers are kept all the same
    state = scan_study(st, tmp_path)
    assert state.answered_steps("P1") == set()
    assert len(state.answer_entries("P1")) == 1
    log2 = AnswerLog.create(tmp_path, stem=step.answers_stem, ids=plan.answer_ids(step),
                            questionnaire=q)  # fmt: skip
    assert log2.path.name == "qs_P1_02_trial-nasa-tlx-2.answers.jsonl"
    form = FormRun(q, log2, step.index)
    _answer_all(form, lambda item: 35)
    state = scan_study(st, tmp_path)
    assert state.answered_steps("P1") == {2}
    assert step not in plan.pending(state) and plan.steps[4] in plan.pending(state)
    e = read_answers(log2.path)
    assert e.completed and e.score == 35.0 and e.end["metric"] == "q_nasa_tlx"
    assert e.start["participant"] == "P1" and e.start["condition"] == "adaptive"
    assert e.start["trial_number"] == 2 and e.start["step_index"] == 2
    assert [a["item"] for a in e.answers] == [i.id for i in q.items]
    assert all(a["t_answered_s"] >= a["t_shown_s"] for a in e.answers)
    first = read_answers(log.path)  # the aborted file is still there, as written
    assert first.end["reason"] == "aborted by the experimenter"
    assert [a["value"] for a in first.answers] == [70.0]
    lines = [json.loads(x) for x in log.path.read_text().splitlines()]
    assert [x["record"] for x in lines] == ["start", "answer", "end"]
    with pytest.raises(FileExistsError):  # exclusive create: never over an existing file
        open(log.path, "x")


def test_a_torn_answers_file_is_not_done(tmp_path):
    st = study()
    plan = assign_participant(st, tmp_path, "P1")
    step = plan.steps[2]
    log = AnswerLog.create(tmp_path, stem=step.answers_stem, ids=plan.answer_ids(step),
                           questionnaire=step.questionnaire)  # fmt: skip
    form = FormRun(step.questionnaire, log, step.index)
    form.give("mental", 10)
    log._fh.close()  # a crash: no end record, and a torn last line
    with open(log.path, "a") as fh:
        fh.write('{"record": "end", "reas')
    state = scan_study(st, tmp_path)
    assert state.answered_steps("P1") == set() and len(state.answer_entries("P1")) == 1
    (tmp_path / "junk.answers.jsonl").write_text("nothing\n")
    assert any("no start record" in why for _, why in scan_study(st, tmp_path).foreign)


def test_ids_are_made_safe_for_the_file_name(tmp_path):
    q = load_questionnaire("nasa-tlx")
    log = AnswerLog.create(tmp_path, stem="01_trial-x", ids={"study": "s", "participant": "../x"},
                           questionnaire=q)  # fmt: skip
    log.end("aborted")
    assert log.path.parent == tmp_path
    assert log.path.name.startswith("s_x-") and log.path.name.endswith("_01_trial-x.answers.jsonl")
    assert read_answers(log.path).start["participant"] == "../x"
    with pytest.raises(ConfigError, match="unknown questionnaire 'nope'; known: nasa-tlx"):
        load_questionnaire("nope")


# --------------------------------------------------------------------------- summary
SUMMARY_STUDY = """
id = "qsum"
conditions = [{ name = "adaptive", mode = "adaptive" }, { name = "fixed", mode = "fixed" }]
[[blocks]]
trials = 2
duration_s = 1
[practice]
trials = 0
[breaks]
duration_s = 0
[[questionnaires]]
preset = "nasa-tlx"
after = "trial"
[[questionnaires]]
preset = "trust-jian"
after = "condition"
[[questionnaires]]
preset = "trust-jian"
after = "end"
"""


def _log(folder, plan, step, d_m):
    from hitl_app.log.writer import SessionLogWriter

    cfg = plan.session_config(step, simulated=True)
    with SessionLogWriter.create(
        folder, plan.log_ids(step), config=cfg, fsync=False, extra_metadata=plan.metadata(step)
    ) as w:
        for k in range(10):
            w.log("/plant/state", k * 0.04, {"tick": k, "x": [d_m, 0.0, 0.0], "s": 0.0})
            w.log("/control", k * 0.04, {"tick": k, "u_h": 0.0, "u_a": 0.0, "K_a": [0, 0, 0]})


def _answer(folder, plan, step, value) -> None:
    log = AnswerLog.create(folder, stem=step.answers_stem, ids=plan.answer_ids(step),
                           questionnaire=step.questionnaire)  # fmt: skip
    _answer_all(FormRun(step.questionnaire, log, step.index), lambda item: value(item))


def test_scores_are_metrics_in_the_summary(tmp_path):
    import csv

    from hitl_app.study.summary import summarize_study

    st = validate_study(tomllib.loads(SUMMARY_STUDY))
    folder = tmp_path / "qsum"
    folder.mkdir()
    # TLX 40 + 5 p + 5 j (participant p, trial j) in adaptive, 15 more in fixed; trust:
    # full (7) after adaptive, every item at 7 (distrust reversed: 4.5) after fixed
    for p in range(4):
        plan = assign_participant(st, folder, f"P{p}", state=scan_study(st, folder))
        for step in plan.steps:
            cond_extra = 15 if step.condition == "fixed" else 0
            if step.kind == "trial":
                _log(folder, plan, step, 0.1 + 0.01 * p)
            elif step.after == "trial":
                v = 40 + 5 * p + 5 * (step.trial_index or 0) + cond_extra
                _answer(folder, plan, step, lambda item, v=v: v)
            elif step.after == "condition":
                full = step.condition == "adaptive"
                trust = lambda item, full=full: (1 if item.reverse else 7) if full else 7  # noqa: E731
                _answer(folder, plan, step, trust)
            else:
                _answer(folder, plan, step, lambda item, p=p: 1 + p)
    summary = summarize_study(folder, progress=False, jobs=1, figure=False)
    rows = list(csv.DictReader(open(folder / "trials.csv")))
    assert len(rows) == 16 and "q_nasa_tlx" in rows[0] and "q_trust_jian" in rows[0]
    r0 = [r for r in rows if r["participant"] == "P0" and r["condition"] == "adaptive"]
    assert [float(r["q_nasa_tlx"]) for r in r0] == [40.0, 45.0]
    assert [r["q_trust_jian"] for r in r0] == ["", "7.0"]  # on the condition's last trial
    m = summary.stats["metrics"]
    tlx = m["q_nasa_tlx"]
    assert tlx["n"] == 4 and tlx["mean_difference"] == pytest.approx(-15.0)
    assert tlx["label"].startswith("raw NASA-TLX")
    assert m["q_trust_jian"]["mean_difference"] == pytest.approx(7.0 - 4.5)
    mm = tlx["mixed_model"]
    assert mm["fitted"] and mm["condition"]["effect"] == pytest.approx(-15.0, abs=1e-6)
    assert summary.stats["conditions"]["fixed"]["mean"]["q_nasa_tlx"] == pytest.approx(65.0)
    assert summary.stats["questionnaires"]["end_of_study"]["P3"]["q_trust_jian"] == pytest.approx(
        (5 * (8 - 4) + 7 * 4) / 12
    )
    parts = list(csv.DictReader(open(folder / "participants.csv")))
    assert len(parts) == 8
    p1 = next(r for r in parts if r["participant"] == "P1" and r["condition"] == "fixed")
    assert float(p1["q_nasa_tlx"]) == pytest.approx(40 + 5 + 2.5 + 15) and p1["trials"] == "2"


def test_headless_participants_are_complete_without_answers(tmp_path):
    """No one answers the questionnaires of ``study simulate``'s headless participants: they
    are left out of what is pending and complete; on the page (a person, or serve's simulated
    pilot) they stay pending."""
    from hitl_app.study.simulated_study import simulate_study

    s = validate_study(tomllib.loads(STUDY.replace("trials = 2", "trials = 1")))
    result = simulate_study(s, 2, sessions_root=tmp_path, jobs=1, progress=False)
    state = scan_study(s, result.folder)
    for plan in result.plans:
        assert state.headless(plan.participant)
        assert plan.complete(state) and plan.pending(state) == []
    assert sum(state.row_counts()[0]) == 2  # both count for the counterbalancing
    # the same trials run on the page: the questionnaires are pending, not complete
    for e in state.logs:
        e.headless = False
    plan = result.plans[0]
    assert not plan.complete(state)
    asked = [st for st in plan.steps if st.kind == "questionnaire"]
    assert len(asked) == 5  # TLX after each trial, trust after each condition, one at the end
    assert plan.pending(state) == asked
