"""A log message's bytes: JSON without NaN or Infinity (the layout's *Non-finite values*).

:func:`encode_message` serialises ``{"t": ..., **fields}`` directly; a field holding a
non-finite float is dropped into the message's ``nonfinite`` list (:func:`sanitize_fields`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (``json`` ``default`` hook)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite(value: Any) -> bool:
    """Whether every float inside ``value`` (number or nested list) is finite."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | tuple):
        return all(_finite(v) for v in value)
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    return True


def sanitize_fields(fields: Mapping[str, Any], nonfinite: list[str], prefix: str = "") -> dict:
    """A copy of ``fields`` without non-finite values; dropped names are appended to ``nonfinite``.

    numpy values become Python ones; a field holding a non-finite float anywhere is dropped
    (nested objects are walked, their names dotted: ``"a.b"``).
    """
    out: dict[str, Any] = {}
    for key, value in fields.items():
        if hasattr(value, "tolist"):
            value = value.tolist()
        if isinstance(value, Mapping):
            out[key] = sanitize_fields(value, nonfinite, f"{prefix}{key}.")
        elif _finite(value):
            out[key] = value
        else:
            nonfinite.append(f"{prefix}{key}")
    return out


def encode_message(t_s: float, fields: Mapping[str, Any]) -> bytes:
    """The JSON bytes of one message: ``{"t": t_s, **fields}``, never a NaN or Infinity literal.

    The fast path serialises directly; a ``ValueError`` from ``allow_nan=False`` sends the
    message through :func:`sanitize_fields`, which drops non-finite fields into ``nonfinite``.
    """
    payload = {"t": t_s, **fields}
    try:
        text = json.dumps(payload, allow_nan=False, default=_plain, separators=(",", ":"))
    except ValueError:
        nonfinite = list(payload.pop("nonfinite", []) or [])
        payload = sanitize_fields(payload, nonfinite)
        payload["nonfinite"] = nonfinite
        text = json.dumps(payload, allow_nan=False, default=_plain, separators=(",", ":"))
    return text.encode()
