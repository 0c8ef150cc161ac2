"""The package a user installs: the wheel carries the participant's page, and a wheel installed
into a fresh environment serves it from another folder (no source checkout on the path)."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
import urllib.request
import venv
from pathlib import Path

import pytest

import hitl_app

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_the_package_list_names_every_subpackage():
    # the mapped static/ folder makes setuptools take the package list as written: a new
    # subpackage left out of it would be missing from the wheel
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "hitl_app").rglob("__init__.py")
    }
    assert found | {"hitl_app.static"} == listed
    assert PYPROJECT["tool"]["setuptools"]["package-dir"] == {"hitl_app.static": "static"}


def test_the_version_has_one_home():
    out = subprocess.run(
        [sys.executable, "-m", "hitl_app", "--version"], capture_output=True, text=True, cwd=ROOT
    )
    assert out.returncode == 0 and out.stdout.strip() == f"hitl-app {hitl_app.__version__}"
    assert "version" in PYPROJECT["project"]["dynamic"]


@pytest.mark.slow
def test_a_wheel_installed_elsewhere_serves_the_participant_page(tmp_path):
    dist = tmp_path / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = dist.glob("hitl_app-*.whl")
    names = subprocess.run(
        [sys.executable, "-m", "zipfile", "-l", str(wheel)], capture_output=True, text=True
    ).stdout
    shipped = {Path(f).name for f in (ROOT / "static").iterdir() if f.is_file()}
    for name in shipped:
        assert f"hitl_app/static/{name}" in names, name
    # a fresh environment; its dependencies come from this interpreter's site-packages, the
    # package itself only from the wheel (its own site-packages come first on the path)
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    install = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "--no-deps",
            "-q",
            str(wheel),
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert install.returncode == 0, install.stderr[-2000:]
    elsewhere = tmp_path / "lab"
    elsewhere.mkdir()
    where = subprocess.run(
        [str(py), "-c", "import hitl_app.gui.page_server as g; print(g.static_dir())"],
        capture_output=True,
        text=True,
        cwd=elsewhere,  # fmt: skip
    )
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(env_dir), where.stdout
    serve = subprocess.Popen(
        [
            str(py),
            "-m",
            "hitl_app",
            "serve",
            "--port",
            "0",
            "--console-port",
            "0",
            "--page-port",
            "0",
            "--duration",
            "5",
        ],  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=elsewhere,
    )
    try:
        line = serve.stdout.readline()
        url = re.search(r"participant\s+(http://\S+)", line)
        assert url, line + (serve.stderr.read() if serve.poll() is not None else "")
        with urllib.request.urlopen(url.group(1), timeout=20) as reply:
            page = reply.read().decode("utf-8")
            assert reply.status == 200
        assert "<html" in page.lower() and "page.js" in page
    finally:
        serve.terminate()
        serve.communicate(timeout=30)
    assert serve.returncode == 0
