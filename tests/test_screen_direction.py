"""A device's "right" moves the tip to the right on the participant's screen.

End to end without a browser: the real input hub turns a device reading into u_h, the real
plant moves the tip, :func:`~hitl_app.sim.plant.world_pose` places it in the world, and the
participant view's own camera (:meth:`ParticipantView.aim`, as it follows the road) says
where that is on the screen. The browser test (``test_browser_robot.py``) checks the same on
the drawn pixels.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from hitl_app.config import InputConfig, load_preset
from hitl_app.gui.participant import ParticipantView
from hitl_app.session.steering import InputHub
from hitl_app.sim.plant import VehicleManipulator, world_pose
from hitl_app.sim.track import build_track


class _Camera:
    up_direction = position = look_at = None


class _Client:
    """What :meth:`ParticipantView.aim` touches of a viser client."""

    def __init__(self) -> None:
        self.camera = _Camera()

    def atomic(self):
        return contextlib.nullcontext()


def _screen_x(point, cam: _Camera) -> float:
    """The point's horizontal screen coordinate (m at the ground, right positive) seen by a
    camera at ``position`` looking at ``look_at`` with ``up_direction`` (three.js: the
    screen's right is forward x up)."""
    pos, at, up = (
        np.asarray(v, dtype=float) for v in (cam.position, cam.look_at, cam.up_direction)
    )
    fwd = (at - pos) / np.linalg.norm(at - pos)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    return float(np.dot(np.array([point[0], point[1], 0.0]) - pos, right))


def _tip_on_screen_after(device: str, reading: float, seconds: float = 1.0) -> tuple[float, float]:
    cfg = load_preset("paper")
    track = build_track(cfg.scenario, cfg.seed)
    plant = VehicleManipulator(cfg.game, dt=cfg.dt)
    x = plant.reset()
    t = [0.0]
    hub = InputHub(InputConfig(device=device), clock=lambda: t[0])
    client = _Client()
    n = int(round(seconds / cfg.dt))
    screen = []
    for k in range(n + 1):
        t[0] = k * cfg.dt
        s = track.speed * t[0]
        pose = world_pose(track, s, x)
        # the camera the participant's page has at this tick (it follows the road)
        ParticipantView.follow_pose(client, pose)
        screen.append(_screen_x(pose.tip, client.camera) - _screen_x(pose.reference, client.camera))
        hub.push(reading, device, t[0])
        u_h = hub.read(t[0], x).u_h
        x = plant.step(u_h, 0.0, np.zeros(2))
    return screen[0], screen[-1]


@pytest.mark.parametrize(
    "device, right",
    [("slider", 1.0), ("gamepad", 0.8), ("keyboard", 1)],
)
def test_right_on_the_device_moves_the_tip_right_on_the_screen(device, right):
    x0, x1 = _tip_on_screen_after(device, right)
    assert x0 == pytest.approx(0.0, abs=1e-9)
    assert x1 > 0.2, f"{device}: right moved the tip {x1:+.3f} m on the screen"
    x0, x1 = _tip_on_screen_after(device, -right)
    assert x1 < -0.2, f"{device}: left moved the tip {x1:+.3f} m on the screen"


def test_positive_d_m_is_drawn_left_of_the_reference():
    # the model's side of the convention (the plant's docstring): d_m > 0 is screen-left
    cfg = load_preset("paper")
    track = build_track(cfg.scenario, cfg.seed)
    client = _Client()
    for s in (0.0, 17.0, 40.0):
        pose = world_pose(track, s, np.array([0.5, 0.0, 0.0]))
        ParticipantView.follow_pose(client, pose)
        cam = client.camera
        assert _screen_x(pose.tip, cam) - _screen_x(pose.reference, cam) == pytest.approx(-0.5)


def test_the_view_draws_the_start_pose_and_tells_the_page_what_to_show():
    import viser

    from hitl_app.session.snapshot import Snapshot

    cfg = load_preset("paper")
    track = build_track(cfg.scenario, cfg.seed)
    sent: list[dict] = []
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = ParticipantView(server, is_participant=lambda cid: True, on_page=sent.append)
        assert view.page_state()["screen"]["title"] == "Welcome"  # nothing decided yet
        view.set_track(track, 300.0)  # longer than the track's 120 s: the road goes on
        start = world_pose(track, 0.0, np.zeros(3))
        # before the first tick the tip is drawn where it is (on its target), not at the car
        assert np.allclose(view.scene.tip.position[:2], start.tip, atol=1e-6)
        assert np.allclose(view.scene.ref_marker.position[:2], start.reference, atol=1e-6)
        assert not np.allclose(start.tip, start.vehicle)
        assert view.scene._ref_s[-1] >= track.speed * 300.0
        view.show_screen("instructions", "", "Track the ring.")
        msg = sent[-1]
        assert msg["type"] == "page" and msg["screen"]["text"] == "Track the ring."
        assert msg["screen"]["button"] == "Start"
        view.set_device("keyboard")
        assert sent[-1]["device"] == "keyboard" and sent[-1]["slider"]["spring"] is True
        view.set_slider(2.0, False)  # input.slider_spring = false: the slider stays put
        assert sent[-1]["slider"] == {"full_scale": 2.0, "spring": False}
        view.show_screen(None)
        assert sent[-1]["screen"] is None
        for k in range(4):
            view.update(Snapshot(k=k, x=(0.2, 2.0, 0.0), off_road=True, tip=start.tip))
        dev = [m for m in sent if m["type"] == "dev"]
        # every tick's readout, with its tick: the page shows it when the frame draws it
        assert [m["k"] for m in dev] == [0, 1, 2, 3]
        assert dev[-1] == {"type": "dev", "d_m": 0.2, "off_road": True, "k": 3, "run": 1}
        # the next session's track is a new run: its ticks, numbered from 0 again, are told
        # apart from this one's on the frame's tick marker and in the readouts
        view.set_track(track, 300.0)
        assert view.scene.marker.position[0] == -1.0 and view.scene.marker.position[2] == 2.0
        view.update(Snapshot(k=0, x=(0.1, 0.0, 0.0), input_seq=7, tip=start.tip))
        assert tuple(view.scene.marker.position) == (0.0, 7.0, 2.0)
        assert sent[-1]["run"] == 2 and sent[-1]["k"] == 0
    finally:
        server.stop()


def test_input_to_screen_latency_is_input_to_the_first_frame_drawing_its_effect():
    from hitl_app.bench.gui import REST_TICKS, input_to_screen_ms
    from hitl_app.errors import HitlError

    n = 80
    u_h = np.zeros(n)
    u_h[30:40] = -1.0  # input 1 taken in at tick 30
    u_h[44:46] = 0.0  # (inside the rest: nothing)
    u_h[60:70] = -1.0  # input 2 at tick 60, with a dropout that starts no new input
    u_h[63] = 0.0
    tip = np.stack([0.036 * np.arange(n), np.full(n, 1.5)], axis=1)
    # frames: tick k drawn at 1000 + 40 k + 90 ms (float32 positions), some ticks skipped
    ks = [k for k in range(n) if k % 3 != 1]
    frames = np.array([[1000 + 40 * k + 90, np.float32(tip[k, 0]), tip[k, 1]] for k in ks])
    inputs = np.array([1000 + 40 * 30 - 25.0, 1000 + 40 * 60 - 10.0])
    lat = input_to_screen_ms(inputs, u_h, tip, frames)
    # ticks 31 and 61 are never drawn: 32 and 62 are the first frames with the effect
    assert lat == pytest.approx([40 * 32 + 90 - (40 * 30 - 25), 40 * 62 + 90 - (40 * 60 - 10)])
    assert REST_TICKS <= 20
    with pytest.raises(HitlError, match="2 inputs but 1 onsets"):
        input_to_screen_ms(inputs, np.where(np.arange(n) < 50, u_h, 0.0), tip, frames)


def test_a_tick_moves_fixed_geometry_only_and_the_arm_and_preview_touch_their_ends():
    """Per tick only transforms (and a visibility when a count changes) leave for the
    browser, in one flushed atomic block; the arm's pieces run from the tip back to the
    vehicle, the preview's from the target ring's edge on."""
    import viser

    from hitl_app.gui import participant as pv
    from hitl_app.session.snapshot import Snapshot

    cfg = load_preset("paper")
    track = build_track(cfg.scenario, cfg.seed)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = pv.ParticipantView(server, is_participant=lambda cid: True)
        view.set_track(track)
        ws = server._websock_server
        sent: list = []
        queue = ws.queue_message
        ws.queue_message = lambda m: (sent.append(m), queue(m))[1]
        flushes: list = []
        flush = server.flush
        server.flush = lambda: (flushes.append(len(sent)), flush())[1]
        x = np.array([0.4, 1.2, 0.1])
        s = 5.0
        pose = world_pose(track, s, x)
        for k in range(3):
            view.update(
                Snapshot(
                    k=k, s=s, x=tuple(x), vehicle=tuple(pose.vehicle), tip=tuple(pose.tip),
                    heading=float(pose.vehicle_heading), reference=tuple(pose.reference),
                    centre=tuple(pose.centre), road_heading=float(pose.road_heading),
                    input_seq=7,
                )
            )  # fmt: skip
        kinds = {type(m).__name__ for m in sent}
        assert kinds <= {
            "SetPositionMessage", "SetOrientationMessage", "SetSceneNodeVisibilityMessage",
        }, kinds  # fmt: skip
        assert len(flushes) == 3  # one explicit flush a tick
        # the tick marker: (tick, input seq)
        assert tuple(view.scene.marker.position[:2]) == (2.0, 7.0)
        # the arm: from the tip back, the last piece starting at the vehicle
        arm = [h for h in view.scene.arm if h.visible]
        d = np.hypot(*(pose.tip - pose.vehicle))
        assert len(arm) == int(np.ceil(d / pv.ARM_PIECE_M))
        u = (pose.tip - pose.vehicle) / d
        first = np.array(arm[0].position[:2])
        np.testing.assert_allclose(first + pv.ARM_PIECE_M * u, pose.tip, atol=1e-6)
        np.testing.assert_allclose(arm[-1].position[:2], pose.vehicle, atol=1e-6)
        # the preview: starts on the target ring's edge, 3 s ahead at most
        prev = [h for h in view.scene.preview if h.visible]
        assert len(prev) >= 10
        start = np.array(prev[0].position[:2])
        assert np.hypot(*(start - pose.reference)) == pytest.approx(pv.REF_RING_M, abs=0.02)
        end = np.array(prev[-1].position[:2])
        assert np.hypot(*(end - pose.reference)) <= pv.PREVIEW_S * track.speed + 0.05
    finally:
        server.stop()
