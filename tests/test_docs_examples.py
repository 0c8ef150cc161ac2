"""The documentation's examples work: every TOML block of README.md and docs/**/*.md passes
``hitl-app config check``, and every shell command a test can run runs.

TOML blocks. A block that is a whole file (a session config, a study, a sweep) is checked
as it stands. A block that is a fragment of a study file (its keys are study keys, but it
has no ``id``, e.g. a ``[[questionnaires]]`` example) is checked inside the built-in
``quick-study``, its tables replacing the study's; a fragment of a session config (keys of
a session config, no ``scenario``) inside the ``paper`` preset. ``config check`` runs on the
file (the same function the command calls; a merged fragment is written as JSON, which
``config check`` reads as well).

Shell blocks (```` ```bash ````, ```` ```sh ````, ```` ```console ````, or an unlabelled
block whose every line is a command): each line (``&&`` splits it) is a command. Commands
that a test can run in seconds without a browser, network or earlier data run as a
subprocess in a scratch folder and must exit 0 (:data:`RUNS`). The others are listed in
:data:`SKIPPED` with why; their arguments are still parsed by the real parser, so a flag
the docs name and the CLI lacks fails here too.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from hitl_app.cli import build_parser, main
from hitl_app.config import SessionConfig
from hitl_app.study.config import StudyConfig

REPO = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```([A-Za-z]*)[^\n]*\n(.*?)^```", re.S | re.M)
SHELL_LANGS = {"bash", "sh", "shell", "console"}
COMMANDS = ("hitl-app", "pip", "python", "ruff")

#: hitl-app subcommands (first words) that run here: quick, no browser, no earlier data
#: (and any hitl-app command with --help)
RUNS = {
    ("config", "check"),
    ("config", "schema"),
    ("design",),
    ("study", "list"),
    ("study", "plan"),
}

#: what is not run, and why (each is still parsed by the real argparse parser)
SKIPPED = {
    ("serve",): "a server that runs until Ctrl-C; tests/test_browser_serve.py drives it",
    ("run",): "a real-time session of up to minutes; tests/test_session_live.py runs one",
    ("simulate",): "minutes of CPU on two shared cores; tests/test_simulation_study.py",
    ("study", "simulate"): "minutes of CPU; tests/test_study.py simulates a small study",
    ("study", "summary"): "needs a study folder written by the commands before it",
    ("study", "status"): "needs a study folder written by the commands before it",
    ("replay",): "needs a session log written by the commands before it",
    ("recover",): "needs a crashed session log",
    ("export",): "needs session logs written by the commands before it",
    ("sweep",): "a Dask cluster and minutes of CPU; tests/test_sweep.py runs small sweeps",
    ("bench",): "every speed target: many minutes; run by hand (hitl-app bench)",
    ("pip",): "installs packages (network, changes the environment)",
    ("python",): "the whole test suite (python -m pytest): this test is part of it",
    ("ruff",): "the linter: run before every commit, not from a test",
}


def doc_files() -> list[Path]:
    docs = REPO / "docs"
    found = sorted(docs.rglob("*.md")) if docs.is_dir() else []
    return [REPO / "README.md", *found]


def blocks(lang_wanted: set[str] | None) -> list[tuple[str, str, str]]:
    """(file:line, language, text) of every fenced block."""
    out = []
    for path in doc_files():
        text = path.read_text()
        for m in FENCE.finditer(text):
            lang = m.group(1).lower()
            line = text.count("\n", 0, m.start()) + 1
            if lang_wanted is None or lang in lang_wanted:
                out.append((f"{path.relative_to(REPO)}:{line}", lang, m.group(2)))
    return out


TOML_BLOCKS = blocks({"toml"})


def _shell_lines(text: str) -> list[str] | None:
    """The commands of a block, or None if it is no shell block (a tree, a table, code)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    lines = [ln[2:] if ln.startswith("$ ") else ln for ln in lines]
    if not lines or not all(ln.split()[0] in COMMANDS for ln in lines):
        return None
    out = []
    for ln in lines:
        for part in ln.split("&&"):
            words = shlex.split(part, comments=True)
            if words:
                out.append(shlex.join(words))
    return out


def shell_commands() -> list[tuple[str, str]]:
    cmds = []
    for where, lang, text in blocks(None):
        if lang and lang not in SHELL_LANGS:
            continue
        lines = _shell_lines(text)
        if lines is None:
            assert lang not in SHELL_LANGS, f"{where}: a {lang} block with a non-command line"
            continue
        cmds += [(where, c) for c in lines]
    return cmds


SHELL = shell_commands()


def _key(words: list[str]) -> tuple[str, ...]:
    if words[0] != "hitl-app":
        return (words[0],)
    return tuple(words[1:3]) if words[1:2] in (["config"], ["study"]) else (words[1],)


def _kind(key: tuple[str, ...], words: list[str]) -> str:
    if key in RUNS or (words[0] == "hitl-app" and "--help" in words):
        return "run"
    if key in SKIPPED:
        return "skip"
    raise AssertionError(f"{key}: a documented command this test does not know: add it")


def test_the_docs_have_examples():
    assert len(TOML_BLOCKS) >= 2 and len(SHELL) >= 3, (TOML_BLOCKS, SHELL)


def _fragment_into(data: dict) -> dict:
    """A fragment inside its whole file (module docstring), else the block as it stands."""
    study_keys = set(StudyConfig.model_fields) - set(SessionConfig.model_fields)
    if "id" not in data and set(data) <= set(StudyConfig.model_fields) and set(data) & study_keys:
        from hitl_app.study.config import STUDY_PRESET_DIR

        base = REPO / "hitl_app" / "presets" / STUDY_PRESET_DIR / "quick-study.toml"
        return tomllib.loads(base.read_text()) | data
    if set(data) <= set(SessionConfig.model_fields) and "scenario" not in data and data:
        paper = tomllib.loads((REPO / "hitl_app" / "presets" / "paper.toml").read_text())
        return paper | data
    return data


@pytest.mark.parametrize("where,text", [(w, t) for w, _, t in TOML_BLOCKS], ids=lambda v: v[:40])
def test_toml_blocks_pass_config_check(where, text, tmp_path, capsys):
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        pytest.fail(f"{where}: not valid TOML: {err}")
    data = _fragment_into(data)
    path = tmp_path / "example.toml"
    if data is not None and data != tomllib.loads(text):  # a fragment, merged: as JSON
        path = tmp_path / "example.json"
        path.write_text(json.dumps(data))
    else:
        path.write_text(text)
    rc = main(["config", "check", str(path)])
    out = capsys.readouterr()
    assert rc == 0, f"{where}: config check failed:\n{out.err}"
    assert ": OK (" in out.out


@pytest.mark.parametrize("where,cmd", SHELL, ids=lambda v: v[:50])
def test_shell_commands_parse_and_the_safe_ones_run(where, cmd, tmp_path):
    words = shlex.split(cmd)
    key = _key(words)
    kind = _kind(key, words)
    if words[0] == "hitl-app" and "--help" not in words:  # --help: exits 0, run below
        try:
            build_parser().parse_args(words[1:])
        except SystemExit as err:
            pytest.fail(f"{where}: `{cmd}` does not parse (exit {err.code})")
    if kind == "skip":
        pytest.skip(f"{where}: `{cmd}`: {SKIPPED[key]}")
    out = subprocess.run(
        [sys.executable, "-m", "hitl_app", *words[1:]],
        cwd=tmp_path, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert out.returncode == 0, f"{where}: `{cmd}` exited {out.returncode}:\n{out.stderr}"
