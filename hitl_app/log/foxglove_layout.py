"""The Foxglove layout a session log opens with (:mod:`hitl_app.log.foxglove` has the
rest): ``hitl_app/presets/foxglove/layout.json``, stored in every log as the
``foxglove.layout`` metadata record and beside every export as ``foxglove-layout.json``."""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

__all__ = ["LAYOUT_FILE", "LAYOUT_METADATA", "layout", "layout_json", "preset_text"]

from hitl_app.log.layout import LAYOUT_METADATA

LAYOUT_FILE = "foxglove-layout.json"


def preset_text(name: str) -> str:
    """A file of ``hitl_app/presets/foxglove`` as text."""
    return (resources.files("hitl_app") / "presets" / "foxglove" / name).read_text("utf-8")


@cache
def layout_json() -> str:
    """The layout as JSON text (the ``foxglove.layout`` record's value)."""
    return json.dumps(json.loads(preset_text("layout.json")), separators=(",", ":"))


def layout() -> dict[str, Any]:
    """The layout shipped with the package (module docstring), a fresh dict."""
    return json.loads(layout_json())
