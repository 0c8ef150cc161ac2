"""Values beyond any limit: one line and exit 2, or an ignored answer with a reason.

Each case as the CLI's ``main`` runs it (in this process: the output is what a person sees)
or as the questionnaire's check sees a page's answer.
"""

from __future__ import annotations

import json

import pytest
from study_fixtures import TINY_STUDY

from hitl_app.cli import main
from hitl_app.study.questionnaire import SliderItem, TextItem, check_answer

QUESTIONNAIRE = """
[[questionnaires]]
after = "end"
[questionnaires.define]
name = "q"
title = "Q"
score = "none"
[[questionnaires.define.items]]
id = "s"
type = "slider"
text = "x"
"""


def _one_line(capsys, argv: list[str]) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, (rc, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    ("name", "text", "says"),
    [
        ("deep.json", '{"a":' * 100_000 + "1" + "}" * 100_000, "nested too deeply"),
        ("deep.toml", "a = " + "[" * 100_000 + "]" * 100_000 + "\n", "nested too deeply"),
        ("dur.toml", TINY_STUDY.replace("duration_s = 3.0", "duration_s = 1e300"), "14400"),
        ("seed.toml", TINY_STUDY.replace("seed = 1", "seed = " + "1" + "0" * 26), "seed"),
        ("slider.toml", TINY_STUDY + QUESTIONNAIRE + "max = 1e300\nstep = 1e-300\n", "max"),
        ("step.toml", TINY_STUDY + QUESTIONNAIRE + "step = true\n", "step"),
    ],
)
def test_config_check_of_a_hostile_file_is_one_line(tmp_path, capsys, name, text, says):
    (tmp_path / name).write_text(text)
    err = _one_line(capsys, ["config", "check", str(tmp_path / name)])
    assert says in err


@pytest.mark.parametrize(
    ("override", "says"),
    [
        ("seed=" + "9" * 5000, "a number too long"),
        ("game.x0=" + "[" * 5000 + "]" * 5000, "nested too deeply"),
    ],
)
def test_a_hostile_set_is_one_line(tmp_path, capsys, override, says):
    err = _one_line(capsys, ["simulate", "--set", override, "--out", str(tmp_path / "o")])
    assert says in err and "9999" not in err  # the value itself is not echoed whole


def test_a_deep_sweep_set_is_one_line(tmp_path, capsys):
    deep = "[" * 5000 + "]" * 5000
    p = tmp_path / "s.toml"
    p.write_text(f'name = "d"\n[base]\npreset = "paper"\nset = ["game.x0={deep}"]\n')
    assert "nested too deeply" in _one_line(capsys, ["config", "check", str(p)])


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["study", "simulate", "quick-study", "--participants", "1000000000"], "1 to 10000"),
        (["study", "simulate", "quick-study", "--participants", "1", "--jobs", "0"], "1 to 64"),
        (["study", "simulate", "quick-study", "--participants", "1", "--jobs", "100000"], "1 to"),
        (["sweep", "jg-choice", "--workers", "100000"], "1 to 64"),
        (["study", "summary", "{tmp}", "--jobs", "0"], "--jobs 0"),
        (["serve", "--max-watchers", "100000"], "--max-watchers"),
        (["simulate", "--seed", "1" + "0" * 26], "at most 2**63 - 1"),
    ],
)
def test_limits_that_fit_the_machine(tmp_path, capsys, argv, says):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert says in _one_line(capsys, argv)


def test_a_sweep_beyond_the_task_bound_is_refused_before_it_is_built(tmp_path, capsys):
    from hitl_app.sweep.spec import MAX_TASKS

    p = tmp_path / "big.toml"
    p.write_text(
        'name = "big"\n[base]\npreset = "paper"\n[[axes]]\nkey = "seed"\n'
        "random = { low = 0, high = 100000, n = 10000, integer = true }\n"
        "[replicates]\nn = 6\n"
    )
    assert f"60000 tasks; at most {MAX_TASKS}" in _one_line(capsys, ["config", "check", str(p)])


def test_hostile_answers_are_refused_with_a_reason():
    slider = SliderItem(id="s", type="slider", text="x")
    value, why = check_answer(slider, int("9" * 4000))
    assert value is None and "too long" in why
    text = TextItem(id="t", type="text", text="x", required=True)
    value, why = check_answer(text, "ab\ud800cd")  # a lone surrogate (JSON "\\ud800")
    assert value is None and "not valid Unicode" in why
    assert check_answer(text, "   ") == (None, "t: an answer is required")
    assert check_answer(text, "  fine ") == ("fine", None)
    optional = TextItem(id="o", type="text", text="x")
    assert check_answer(optional, "   ") == (None, None)
    assert json.loads('"\\ud800"') == "\ud800"  # what a page can send


def test_a_slider_with_a_step_of_true_is_refused():
    with pytest.raises(ValueError, match="step"):
        SliderItem(id="s", type="slider", text="x", step=True)
    with pytest.raises(ValueError):
        SliderItem(id="s", type="slider", text="x", max=1e300, step=1e-300)


def test_a_sweep_seed_beyond_64_bits_is_one_line(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(f'name = "s"\n[base]\npreset = "paper"\n[replicates]\nseeds = [{10**26}]\n')
    assert "seeds" in _one_line(capsys, ["config", "check", str(p)])
