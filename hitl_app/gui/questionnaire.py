"""A questionnaire item on the participant's page: the screen message the page draws.

The conductor decides which item shows (:class:`~hitl_app.serve.state.FormView`); this module
only turns it into what the wrapper page (``static/questionnaire.js``) draws full screen: the
questionnaire's title, "Question n of N" with a progress bar, the intro above the first item,
the question, its control and a Next button that stays disabled until the item is answered
(an item that is not required can be left empty). The page answers with
``{"type": "answer", "step", "item", "value"}``.

Controls, each usable with the mouse (or touch) and the keyboard:

- ``likert``: a row of numbered boxes with their labels; a click or the number key picks one;
- ``slider``: a visual-analogue line with an anchor at each end and no mark until the
  participant clicks (or drags) on it; the arrow keys then move the mark by one step;
- ``choice``: a column of large buttons, a click or the number key picks one;
- ``text``: a text box.

Enter is Next once the item is answered. The direct viser URL (an experimenter watching)
shows the item as a modal, read only.
"""

from __future__ import annotations

from typing import Any

__all__ = ["form_markdown", "form_screen"]


def form_screen(
    *,
    step: int,
    title: str,
    n: int,
    count: int,
    item: dict[str, Any],
    intro: str = "",
    error: str = "",
) -> dict[str, Any]:
    """The page's screen message for one item (``ParticipantView.show_form`` sends it)."""
    return {
        "title": title,
        "text": intro,
        "left": True,
        "form": {
            "step": step,
            "n": n,
            "count": count,
            "progress": f"Question {n} of {count}",
            "item": item,
            "error": error,
            "next": "Finish" if n == count else "Next",
        },
    }


def form_markdown(msg: dict[str, Any]) -> str:
    """The item as the watchers' viser modal shows it (read only)."""
    f = msg["form"]
    item = f["item"]
    lines = [f"{f['progress']}", "", f"**{item['text']}**"]
    if item["type"] == "likert":
        lines.append("")
        lines.append(f"{item['points']} points: {' … '.join(item['labels'])}")
    elif item["type"] == "slider":
        lines += ["", f"{item.get('low_label', '')} ← → {item.get('high_label', '')}"]
    elif item["type"] == "choice":
        lines += ["", *[f"- {o}" for o in item["options"]]]
    lines += ["", "_The participant answers on their page._"]
    return "\n".join(lines)
