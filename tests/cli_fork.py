"""Many CLI commands as real processes, each forked from one interpreter that imported the CLI.

``python -m hitl_app ...`` costs 1-2 s before a command does anything: the interpreter, then
numpy, scipy, pydantic and the config models, imported as the command needs them. For 30
commands that is most of a test file's time. Here one helper interpreter imports those once,
then forks a child per command: the child is a fresh process (its own exit code, stdout and
stderr, nothing shared with the test's process) that runs ``hitl_app/__main__.py`` as
``python -m hitl_app`` does and ends as the interpreter ends it (an uncaught exception: its
traceback and exit code 1). What it cannot see is an error at import time of the CLI itself:
the helper's own start then fails, and :func:`run_many` says so.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

# what the commands import (python -X importtime -m hitl_app ...): paid once in the helper
PRELOAD = (
    "hitl_app.cli",
    "hitl_app.config",
    "hitl_app.session.runtime",
    "hitl_app.log.reader",
    "hitl_app.session.replay",
    "hitl_app.study.cli",
    "hitl_app.sweep.spec",
)

FORKER = r"""
import importlib, json, os, runpy, sys
for name in sys.argv[2:]:
    importlib.import_module(name)

def child(req):
    os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
    for fd, name in ((1, "out"), (2, "err")):
        os.dup2(os.open(req[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644), fd)
    os.chdir(req["cwd"])
    sys.argv = ["hitl_app", *req["argv"]]
    # as `python -m hitl_app`: SystemExit, an uncaught exception's traceback and exit code 1,
    # atexit handlers and the final flush are the interpreter's own, in this process
    runpy.run_module("hitl_app", run_name="__main__", alter_sys=True)
    sys.exit(0)

reqs = [json.loads(line) for line in sys.stdin]
running, at_once = {}, int(sys.argv[1])
while reqs or running:
    while reqs and len(running) < at_once:
        req = reqs.pop(0)
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:
            child(req)
        running[pid] = req["id"]
    pid, status = os.wait()
    print(json.dumps({"id": running.pop(pid), "code": os.waitstatus_to_exitcode(status)}),
          flush=True)
"""


def run_many(
    commands: list[list[str]], *, cwd: Path, at_once: int = 2, timeout: float = 120
) -> list[subprocess.CompletedProcess]:
    """Run each ``hitl_app`` argument list as its own process, ``at_once`` at a time; the
    results in order, as :func:`subprocess.run` with ``capture_output=True, text=True``
    gives them. A command that hangs makes the whole call hit ``timeout``."""
    with tempfile.TemporaryDirectory(prefix="cli-fork-") as tmp:
        reqs = [
            {"id": i, "argv": argv, "cwd": str(cwd), "out": f"{tmp}/{i}.o", "err": f"{tmp}/{i}.e"}
            for i, argv in enumerate(commands)
        ]
        helper = subprocess.run(
            [sys.executable, "-c", FORKER, str(at_once), *PRELOAD],
            input="".join(json.dumps(r) + "\n" for r in reqs),
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=cwd,
        )
        codes = {}
        for line in helper.stdout.splitlines():
            got = json.loads(line)
            codes[got["id"]] = got["code"]
        if helper.returncode != 0 or len(codes) != len(reqs):
            raise AssertionError(f"the CLI's fork helper failed: {helper.stderr[-2000:]}")
        return [
            subprocess.CompletedProcess(
                ["hitl_app", *r["argv"]],
                codes[r["id"]],
                Path(r["out"]).read_text(errors="replace"),
                Path(r["err"]).read_text(errors="replace"),
            )
            for r in reqs
        ]
