"""Writes docs/log-format.md from the log's own definitions (hitl_app.log.layout): the module's
docstring and one table per channel from CHANNELS. `python docs/gen_log_format.py` rewrites
the page; tests/test_docs.py fails when the page and the code disagree."""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

from hitl_app.log import layout as log

PAGE = Path(__file__).with_name("log-format.md")


def _rst_to_md(text: str) -> str:
    return text.replace("``", "`").replace(":func:", "").replace(":meth:", "").replace(":data:", "")


def _type(field: dict) -> str:
    kind = field.get("type", "")
    if kind == "array":
        kind = f"array of {field.get('items', {}).get('type', '?')}"
    return kind


def render() -> str:
    doc = inspect.getdoc(log) or ""
    title, _, body = doc.partition("\n\n")
    out = [
        "# The session log",
        "",
        "<!-- written by docs/gen_log_format.py from hitl_app/log/layout.py: edit those -->",
        "",
        _rst_to_md(title),
        "",
        _rst_to_md(body),
        "",
        "## Channels",
        "",
        "Every message has `t` (session time, s) and `nonfinite` (the names of fields dropped "
        "because their value was not finite). The unit of a field is in brackets at the end "
        "of its description, as Foxglove shows it.",
    ]
    for topic, schema in log.CHANNELS.items():
        out += ["", f"### `{topic}` ({schema['title']})", "", schema["description"], ""]
        out += ["| field | type | description |", "|---|---|---|"]
        for name, field in schema["properties"].items():
            if name in log.RESERVED_FIELDS:
                continue
            text = field.get("description", "").replace("|", "\\|")
            out.append(f"| `{name}` | {_type(field)} | {text} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    text = render()
    if "--check" in sys.argv:
        sys.exit(0 if PAGE.read_text(encoding="utf-8") == text else 1)
    PAGE.write_text(text, encoding="utf-8")
