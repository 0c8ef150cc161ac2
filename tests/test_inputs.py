"""Input sources: validation, dead zone, gain, clamp, staleness, scripts, policies, threads."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from hitl_app.session.inputs import (
    InputSample,
    InputSource,
    PolicyInput,
    ScriptedInput,
    coerce_value,
)
from hitl_app.session.steering import LatestValueInput, shape_input

X = np.zeros(3)


def test_all_sources_satisfy_the_protocol() -> None:
    for src in (LatestValueInput(), ScriptedInput([0.0], dt=0.04), PolicyInput(lambda t, x: 0.0)):
        assert isinstance(src, InputSource)


@pytest.mark.parametrize(
    ("value", "flag"),
    [
        (float("nan"), "nonfinite"),
        (float("inf"), "nonfinite"),
        (-np.inf, "nonfinite"),
        (10**400, "nonfinite"),
        ("0.5", "invalid"),
        (None, "invalid"),
        (True, "invalid"),
        ([0.1], "invalid"),
        (object(), "invalid"),
        (np.array([0.1, 0.2]), "invalid"),
    ],
)
def test_coerce_rejects(value: object, flag: str) -> None:
    assert coerce_value(value) == (None, flag)


@pytest.mark.parametrize("value", [0.25, 1, np.float32(0.25), np.int64(1), np.array(0.25)])
def test_coerce_accepts_real_numbers(value: object) -> None:
    v, why = coerce_value(value)
    assert why is None and v == pytest.approx(float(np.asarray(value)))


def test_shape_dead_zone_gain_and_clamp() -> None:
    kw = dict(dead_zone=0.1, gain=2.0, u_max=1.5, full_scale=1.0)
    assert shape_input(0.05, **kw) == (0.0, frozenset({"deadzone"}))
    assert shape_input(-0.1, **kw) == (0.0, frozenset({"deadzone"}))
    u, f = shape_input(0.55, **kw)  # (0.55 - 0.1) / 0.9 * 2 = 1.0
    assert u == pytest.approx(1.0) and f == frozenset()
    u, f = shape_input(-0.55, **kw)
    assert u == pytest.approx(-1.0) and f == frozenset()
    assert shape_input(1.0, **kw) == (1.5, frozenset({"clamped"}))  # 2.0 clamped to 1.5
    assert shape_input(-5.0, **kw) == (-1.5, frozenset({"clamped"}))
    # no step at the dead-zone edge, and full scale keeps its size
    assert shape_input(0.1 + 1e-9, dead_zone=0.1)[0] == pytest.approx(0.0, abs=1e-8)
    assert shape_input(1.0, dead_zone=0.1)[0] == pytest.approx(1.0)
    assert shape_input(0.3, gain=-2.0) == (pytest.approx(-0.6), frozenset())


def test_latest_value_drops_bad_pushes_and_keeps_the_good_one() -> None:
    src = LatestValueInput(gain=1.0, u_max=1.0, device="slider")
    s = src.read(0.0, X)
    assert s.u_h == 0.0 and s.flags == {"no_input", "neutral"}
    assert src.push(0.4, t_received=0.0)
    for bad in (float("nan"), float("inf"), "abc", None):
        assert not src.push(bad, t_received=0.01)
    s = src.read(0.02, X)
    assert s.u_h == pytest.approx(0.4) and s.raw == 0.4 and s.device == "slider"
    assert s.flags == {"nonfinite", "invalid"}
    assert s.age_s == pytest.approx(0.02)
    s = src.read(0.06, X)  # flags only for rejections since the previous read
    assert s.flags == frozenset() and s.u_h == pytest.approx(0.4)
    assert src.counts() == {"accepted": 1, "invalid": 2, "nonfinite": 2}
    assert math.isfinite(s.u_h)


def test_latest_value_only_nan_stays_neutral() -> None:
    src = LatestValueInput()
    src.push(float("nan"), "gamepad", 0.0)
    s = src.read(0.0, X)
    assert s.u_h == 0.0 and s.flags == {"nonfinite", "no_input", "neutral"}


def test_latest_value_clamps_and_dead_zone() -> None:
    src = LatestValueInput(dead_zone=0.2, gain=3.0, u_max=2.0, full_scale=1.0)
    src.push(0.1, "gamepad", 0.0)
    s = src.read(0.0, X)
    assert s.u_h == 0.0 and s.flags == {"deadzone"} and s.raw == 0.1
    src.push(0.6, "gamepad", 0.0)  # (0.6 - 0.2) / 0.8 * 3 = 1.5
    assert src.read(0.0, X).u_h == pytest.approx(1.5)
    src.push(-1.0, "gamepad", 0.0)  # -3 clamped
    s = src.read(0.0, X)
    assert s.u_h == -2.0 and s.flags == {"clamped"} and s.raw == -1.0


def test_latest_value_stale_timeout() -> None:
    src = LatestValueInput(stale_after_s=0.2)
    src.push(0.5, "gamepad", 1.0)
    assert src.read(1.2, X).u_h == 0.5  # exactly at the limit: still fresh
    s = src.read(1.25, X)
    assert s.u_h == 0.0 and s.flags == {"stale", "neutral"} and s.age_s == pytest.approx(0.25)
    src.push(-0.3, "gamepad", 1.3)
    s = src.read(1.31, X)
    assert s.u_h == -0.3 and s.flags == frozenset()
    never = LatestValueInput(stale_after_s=None)  # a slider sends only on change
    never.push(0.7, "slider", 0.0)
    assert never.read(3600.0, X).u_h == 0.7


def test_latest_value_default_clock_stamps_pushes() -> None:
    now = [10.0]
    src = LatestValueInput(stale_after_s=1.0, clock=lambda: now[0])
    src.push(0.2)
    assert src.read(10.5, X).u_h == 0.2
    assert src.read(11.5, X).flags == {"stale", "neutral"}


def test_latest_value_thread_pushes() -> None:
    src = LatestValueInput(u_max=10.0, full_scale=10.0)  # device ids 0-3 as values
    n_threads, n_push = 4, 2000
    stop = threading.Event()
    seen: list[InputSample] = []

    def reader() -> None:
        while not stop.is_set():
            seen.append(src.read(0.0, X))

    def pusher(i: int) -> None:
        for j in range(n_push):
            src.push(float(i) if j % 10 else float("nan"), f"dev{i}", 0.0)

    rd = threading.Thread(target=reader)
    rd.start()
    ths = [threading.Thread(target=pusher, args=(i,)) for i in range(n_threads)]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    stop.set()
    rd.join()
    c = src.counts()
    assert c["accepted"] == n_threads * n_push * 9 // 10
    assert c["nonfinite"] == n_threads * n_push // 10
    assert all(math.isfinite(s.u_h) for s in seen)
    # every snapshot is consistent: the value matches the device that pushed it
    assert all(s.device == f"dev{int(s.u_h)}" for s in seen if s.raw is not None)
    final = src.read(0.0, X)
    assert final.device == f"dev{int(final.u_h)}"


def test_scripted_by_tick_hold_and_zero() -> None:
    dt = 0.04
    vals = [0.1, 0.2, 0.3]
    hold = ScriptedInput(vals, dt=dt, t0=1.0)
    for k in range(3):
        s = hold.read(1.0 + k * dt, X)
        assert s.u_h == vals[k] and s.flags == frozenset() and s.device == "script"
    s = hold.read(1.0 + 5 * dt, X)
    assert s.u_h == 0.3 and s.flags == {"ended"}
    assert hold.read(0.5, X).flags == {"before", "neutral"}
    zero = ScriptedInput(vals, dt=dt, after_end="zero")
    s = zero.read(3 * dt, X)
    assert s.u_h == 0.0 and s.flags == {"ended", "neutral"}


def test_scripted_by_time_and_clamp() -> None:
    src = ScriptedInput([0.0, 2.0, -2.0], times=[0.0, 1.0, 1.5], u_max=1.0)
    assert src.read(0.99, X).u_h == 0.0
    s = src.read(1.0, X)
    assert s.u_h == 1.0 and s.raw == 2.0 and s.flags == {"clamped"}
    s = src.read(1.7, X)  # zero-order hold of the last sample
    assert s.u_h == -1.0 and s.flags == {"clamped"}
    ends = ScriptedInput([0.5, 0.7], times=[0.0, 1.0], t_end=2.0, after_end="zero")
    assert ends.read(1.9, X).u_h == 0.7
    s = ends.read(2.0, X)
    assert s.u_h == 0.0 and s.flags == {"ended", "neutral"}
    with pytest.raises(ValueError):
        ScriptedInput([0.0, float("nan")], dt=0.04)
    with pytest.raises(ValueError):
        ScriptedInput([0.0, 1.0], times=[0.0, 0.0])
    with pytest.raises(ValueError):
        ScriptedInput([0.0], dt=0.04, times=[0.0])


def test_policy_input_adapter() -> None:
    K_h = np.array([[1.0, 0.5, 0.0]])
    src = PolicyInput(lambda t, x: (-K_h @ x)[0], u_max=2.0, device="sim_human")
    s = src.read(0.0, np.array([0.2, 0.4, 0.0]))
    assert s.u_h == pytest.approx(-0.4) and s.device == "sim_human" and s.flags == frozenset()
    s = src.read(0.0, np.array([10.0, 0.0, 0.0]))
    assert s.u_h == -2.0 and s.flags == {"clamped"}
    bad = PolicyInput(lambda t, x: float("nan"))
    s = bad.read(0.0, X)
    assert s.u_h == 0.0 and s.flags == {"nonfinite", "neutral"}
    arr = PolicyInput(lambda t, x: -K_h @ x)  # a (1,) array is accepted
    assert arr.read(0.0, np.array([1.0, 0.0, 0.0])).u_h == -1.0


def test_bad_settings_raise() -> None:
    with pytest.raises(ValueError):
        LatestValueInput(dead_zone=1.0)
    with pytest.raises(ValueError):
        LatestValueInput(u_max=-1.0)
    with pytest.raises(ValueError):
        LatestValueInput(stale_after_s=0.0)
    with pytest.raises(TypeError):
        PolicyInput(3.0)  # type: ignore[arg-type]


def test_a_value_beyond_the_full_scale_gives_no_more_than_the_full_scale() -> None:
    """A browser can send a gamepad axis of 1e308: no real axis reads more than 1."""
    src = LatestValueInput(gain=2.0, u_max=5.0, full_scale=1.0)
    src.push(1e308, "gamepad", 0.0)
    s = src.read(0.0, X)
    assert s.u_h == 2.0 and "clamped" in s.flags  # gain x full scale, not u_max
    src.push(-3.0, "gamepad", 0.0)
    assert src.read(0.0, X).u_h == -2.0
    src.push(0.5, "gamepad", 0.0)
    s = src.read(0.0, X)
    assert s.u_h == 1.0 and "clamped" not in s.flags
