"""The participant's scene page: viser's own client with the developer interface removed.

The participant must see the scene and nothing else: no control panel, no settings
(⚙, "Configuration & diagnostics"), no scene tree whose eye icons hide ``/road`` or ``/tip``,
and no flash of them while the page loads. viser cannot hide its panel and serves no custom
routes, so the page server serves viser's built client (one self-contained ``index.html``)
itself at ``/view``, with ``static/view.css`` injected into its ``<head>``: the stylesheet
is there before the first paint, so nothing flashes. It hides every element but the WebGL
canvas (``visibility`` is inherited, the canvas opts back in), and the wrapper page holds
the frame with ``pointer-events: none``, so nothing in it can be clicked, dragged or focused
either. The client connects to the participant's viser server through viser's own
``?websocket=`` URL parameter. ``static/view-probe.js`` runs first in the frame: it stamps
the arrival and the drawing of each tick's scene update for the display latency
(:mod:`hitl_app.session.display`).
"""

from __future__ import annotations

import functools
from pathlib import Path

import viser

from hitl_app.errors import HitlError

__all__ = ["viewer_html"]


@functools.cache
def _client_html() -> str:
    path = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
    try:
        return path.read_text(encoding="utf-8")
    except OSError as err:
        raise HitlError(f"viser's client is missing ({path}): {err}") from None


def viewer_html(css: str, script: str = "") -> bytes:
    """viser's client page with ``css`` as the first stylesheet of its ``<head>`` and
    ``script`` (``static/view-probe.js``: the display latency's stamps in the frame) as its
    first script, before viser's own."""
    html = _client_html()
    i = html.find("<head>")
    if i < 0:
        raise HitlError("viser's client page has no <head>: cannot hide its panel")
    i += len("<head>")
    probe = f'<script id="hitl-probe">{script}</script>' if script else ""
    head = f'<style id="hitl-view">{css}</style>{probe}'
    return (html[:i] + head + html[i:]).encode("utf-8")
