"""The docs: the site builds with every link resolved, the log's page is the code's, the README
stays an entry page, and nothing points outside the repository."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def test_the_site_builds_strictly(tmp_path):
    # strict: a broken link, a missing page in the nav or an unknown anchor fails the build
    out = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"},
        timeout=120,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert (tmp_path / "site" / "log-format" / "index.html").is_file()


def test_the_log_format_page_is_written_from_the_code():
    out = subprocess.run(
        [sys.executable, str(DOCS / "gen_log_format.py"), "--check"], capture_output=True, cwd=ROOT
    )
    assert out.returncode == 0, "docs/log-format.md is stale: run python docs/gen_log_format.py"
    from hitl_app.log.layout import CHANNELS

    page = (DOCS / "log-format.md").read_text(encoding="utf-8")
    assert all(f"### `{topic}`" in page for topic in CHANNELS)


def test_every_relative_link_names_a_file_of_the_repository():
    broken = []
    for page in _pages():
        for target in LINK.findall(page.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target):
                continue  # http(s), mailto
            path = (page.parent / target).resolve()
            if not path.exists() or not path.is_relative_to(ROOT):
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken


def test_the_readme_is_an_entry_page():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 200
    blocks = re.findall(r"```bash\n(.*?)```", readme, re.S)
    assert blocks[:2] == [
        "pip install -e . && hitl-app serve\n",
        "pip install -e '.[test]' && ruff check . && python -m pytest -q\n",
    ]
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert blocks[1].strip() in ci


def test_no_file_refers_to_notes_outside_the_repository():
    files = subprocess.run(
        ["git", "ls-files"], capture_output=True, text=True, cwd=ROOT
    ).stdout.split()
    outside = re.compile(r"REFERENCE\.md|DESIGN\.md|\.\./shared|\bshared/")
    found = [
        f
        for f in files
        if f.endswith((".py", ".md", ".toml", ".js", ".html", ".yml"))
        and f != "tests/test_docs.py"
        and outside.search((ROOT / f).read_text(encoding="utf-8", errors="replace"))
    ]
    assert not found
