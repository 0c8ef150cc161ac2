"""What the participant is told about their device: one sentence per device, used by the
instructions, the page's hint when another device is used, and ``serve``'s printed lines.

Plain strings, no viser: the conductor (:mod:`hitl_app.serve.conductor`) builds the
instructions' text with the session's device before the session exists.
"""

from __future__ import annotations

__all__ = [
    "DEVICE_NAME",
    "INSTRUCTIONS",
    "instructions_text",
    "steering_sentence",
    "wrong_device_hint",
]

#: The device as the participant and the experimenter read it.
DEVICE_NAME = {
    "slider": "the slider at the bottom of the page",
    "keyboard": "the arrow keys (hold ← and →)",
    "gamepad": "the gamepad's left stick",
    "simulated": "a simulated participant",
}

_STEERING = {
    "slider": (
        "You steer with the slider at the bottom of the page: drag it to the right and the"
        " tip moves right; to the left, left. {release}"
    ),
    "keyboard": (
        "You steer with the keyboard: hold ← and → (the arrow keys). Hold → and the tip moves"
        " right; hold ← and it moves left. Release the key and the tip stops moving."
    ),
    "gamepad": (
        "You steer with the left stick of the gamepad: push it to the right and the tip moves"
        " right; to the left, left. Let go and the tip stops moving."
    ),
}

INSTRUCTIONS = (
    "You steer the tip of a robot arm on a vehicle that drives along a road.\n\n"
    "Keep your tip (the blue dot) on its target (the orange ring). The orange line shows"
    " where the target goes next. The vehicle is steered by an automation that works with"
    " you; the arm moves with it.\n\n"
    "{steering}\n\n"
    "If the vehicle leaves the road (it turns red), keep your tip on the target: the"
    " automation brings the vehicle back.\n\n"
    "The number at the top is how far your tip is from the target. Each trial starts after"
    " a short countdown."
)


def steering_sentence(device: str, *, spring: bool = True) -> str:
    """How the participant steers with ``device`` (empty for a device without one)."""
    text = _STEERING.get(device, "")
    release = (
        "Let go and it springs back to the middle: the tip stops moving."
        if spring
        else "Let go and it stays where you left it."
    )
    return text.format(release=release)


def instructions_text(device: str, text: str | None = None, *, spring: bool = True) -> str:
    """The instructions for a session on ``device``: the default text with the device's
    steering sentence, or a study's own ``text`` followed by that sentence (the study's
    words cannot name another device than the one the session uses)."""
    steering = steering_sentence(device, spring=spring)
    if text is None:
        return INSTRUCTIONS.format(steering=steering)
    return f"{text.rstrip()}\n\n{steering}" if steering else text


def wrong_device_hint(device: str) -> str:
    """The page's hint when the participant uses another device than the session's."""
    name = {"slider": "the slider", "keyboard": "the arrow keys", "gamepad": "the gamepad"}
    how = {
        "slider": "drag the bar at the bottom of the page",
        "keyboard": "hold ← or →",
        "gamepad": "push its left stick",
    }
    if device not in name:
        return ""
    return f"This session uses {name[device]}: {how[device]}."
