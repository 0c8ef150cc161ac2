"""The public exceptions: one hierarchy in hitl_app.errors, still caught as before."""

from __future__ import annotations

import pytest

from hitl_app import errors
from hitl_app.config import InputConfig
from hitl_app.session.steering import InputHub


@pytest.mark.parametrize(
    ("name", "also"),
    [
        ("ShapeError", ValueError),
        ("NashError", RuntimeError),
        ("PlantError", RuntimeError),
        ("ConfigError", ValueError),
        ("LogFormatError", ValueError),
        ("SessionLogError", RuntimeError),
        ("StudySummaryError", ValueError),
        ("MalformedMessage", ValueError),
    ],
)
def test_every_public_exception_is_a_hitl_error_and_what_it_was(name, also) -> None:
    cls = getattr(errors, name)
    assert issubclass(cls, errors.HitlError) and issubclass(cls, also)


def test_the_modules_that_raise_them_name_the_same_classes() -> None:
    from hitl_app.gui import page_server
    from hitl_app.log import writer as log
    from hitl_app.study import summary

    assert log.SessionLogError is errors.SessionLogError
    assert summary.StudySummaryError is errors.StudySummaryError
    assert page_server.MalformedMessage is errors.MalformedMessage
    with pytest.raises(errors.MalformedMessage):
        page_server.parse_message("not json")


def test_a_person_on_a_simulated_device_is_a_config_error() -> None:
    with pytest.raises(errors.ConfigError, match="input.device must be one of"):
        InputHub(InputConfig(device="simulated"))
