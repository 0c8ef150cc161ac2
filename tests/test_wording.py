"""The device the session uses is the one the participant is told about."""

from hitl_app.config import PERSON_DEVICES
from hitl_app.gui.wording import DEVICE_NAME, instructions_text, wrong_device_hint

SAYS = {
    "slider": "steer with the slider at the bottom of the page",
    "keyboard": "hold ← and →",
    "gamepad": "the left stick of the gamepad",
}


def test_every_device_is_named_in_the_instructions_and_the_others_are_not():
    assert set(SAYS) == set(PERSON_DEVICES)
    for device, words in SAYS.items():
        text = instructions_text(device)
        assert words in text and "push your control" not in text
        for other, theirs in SAYS.items():
            if other != device:
                assert theirs not in text, (device, other)
        assert device in wrong_device_hint(device) or "arrow keys" in wrong_device_hint(device)
        assert DEVICE_NAME[device]
    assert "stays where you left it" in instructions_text("slider", spring=False)


def test_a_studys_own_instructions_get_the_devices_sentence():
    text = instructions_text("keyboard", "Follow the ring with the slider.")
    assert text.startswith("Follow the ring with the slider.")
    assert text.endswith("Release the key and the tip stops moving.")
    assert instructions_text("simulated", "As written.") == "As written."
