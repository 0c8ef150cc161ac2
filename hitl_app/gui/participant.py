"""The participant's view: a viser server showing the track from above, and the steering slider.

What the participant sees and nothing else:

- the track to scale, top-down, scrolling with the vehicle: road edges and the dashed centre
  line (one line-segments primitive each), the vehicle (a box), the manipulator arm (a line
  from the vehicle to its tip), the tip (a sphere coloured by the deviation), the
  manipulator's reference (a ring marker) and a preview of its next :data:`PREVIEW_S` seconds;
- the deviation ``d_m`` as a number in metres, coloured green / amber / red (below
  :data:`DEV_OK_M`, below :data:`DEV_WARN_M`, beyond);
- the block label ("Practice", "Trial n of N", "Break", or a request to wait), and notices
  over the view for the countdown, pause, break (with the time left), the end of a trial and
  of the study (viser modals);
- the steering slider, for the participant's browser only (watchers get a note instead).

The camera is set from the server per client: straight down from :data:`CAMERA_HEIGHT_M`
with a narrow field of view, screen-up along the road's heading, looking a little ahead of the
vehicle; orbit distance is pinned so the participant cannot zoom, and any orbiting is undone
by the next camera update. All scene updates of one frame go in one ``server.atomic()`` block:
:meth:`ParticipantView.update` makes 6 node updates plus 3 camera messages per follow.

Nothing here computes the controller: it draws :class:`~hitl_app.session.runtime.Snapshot`
and the :class:`~hitl_app.sim.track.Track`'s polylines.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np
import viser

from hitl_app.session.runtime import Snapshot
from hitl_app.sim.track import Track

__all__ = ["ParticipantView"]

PREVIEW_S = 3.0  # seconds of the reference ahead shown brightly
CAMERA_HEIGHT_M = 30.0
CAMERA_FOV = math.radians(22.0)  # vertical: about 11.7 m of road across the view height
LOOK_AHEAD_M = 2.5  # the view centre lies this far ahead of the vehicle
DEV_OK_M = 0.1
DEV_WARN_M = 0.3
_Z_ROAD, _Z_REF, _Z_CAR = 0.0, 0.02, 0.05

_COL_EDGE = (225, 225, 225)
_COL_CENTRE = (200, 170, 60)
_COL_REF = (230, 120, 40)
_COL_PREVIEW = (255, 160, 60)
_COL_CAR = (70, 130, 220)
_COL_ARM = (200, 200, 210)
_DEV_COLOURS = ((90, 200, 110), (235, 180, 60), (235, 80, 70))
_DEV_HEX = ("#5ac86e", "#ebb43c", "#eb5046")

WAITING = "Please wait: the experimenter starts the next trial."
SCREENS = {
    "countdown": ("Get ready", ""),
    "paused": ("Paused", "The session is paused."),
    "away": (
        "Paused",
        "The session paused while this page was hidden or closed. It goes on when you are back.",
    ),
    "break": ("Break", "Take a short break. The next trial starts after it."),
    "end": ("Thank you", "This trial is over."),
    "done": ("Thank you", "The study is over. Thank you for taking part."),
}


def _segments(points: np.ndarray, z: float, *, every: int = 1, dash: bool = False) -> np.ndarray:
    """Polyline (N, 2) as segments (M, 2, 3) at height ``z``; ``dash`` keeps every other."""
    p = points[::every]
    seg = np.stack([p[:-1], p[1:]], axis=1)
    if dash:
        seg = seg[::2]
    out = np.empty((seg.shape[0], 2, 3), dtype=np.float32)
    out[..., :2] = seg
    out[..., 2] = z
    return out


def _yaw_wxyz(theta: float) -> tuple[float, float, float, float]:
    return (math.cos(0.5 * theta), 0.0, 0.0, math.sin(0.5 * theta))


def deviation_level(d_m: float) -> int:
    """0 (ok), 1 (warn) or 2 (off) for a deviation ``d_m`` in metres."""
    a = abs(d_m)
    return 0 if a < DEV_OK_M else 1 if a < DEV_WARN_M else 2


class ParticipantView:
    """The participant's viser server and what it draws.

    Parameters
    ----------
    server : viser.ViserServer
        A server of its own (the console has another).
    is_participant : callable (client_id) -> bool
        Whether a viser client is the participant's (its slider counts).
    on_slider : callable (value: float, client_id: int) -> None
        The participant's slider moved (called from viser's thread pool; records intent).
    full_scale : float, optional
        Slider range ``[-full_scale, full_scale]`` in device units.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        is_participant: Callable[[int], bool],
        on_slider: Callable[[float, int], None],
        full_scale: float = 1.0,
    ) -> None:
        self.server = server
        self.is_participant = is_participant
        self.on_slider = on_slider
        self.full_scale = float(full_scale)
        self._lock = threading.Lock()
        self._client_gui: dict[int, list] = {}
        self._sliders: dict[int, object] = {}
        server.gui.configure_theme(
            show_share_button=False, show_logo=False, dark_mode=True, control_width="medium"
        )
        server.gui.set_panel_label("Steering")
        server.scene.set_up_direction("+z")
        server.scene.world_axes.visible = False
        self.label = server.gui.add_markdown(f"**{WAITING}**")
        self.deviation = server.gui.add_html(self._dev_html(None))
        self._modal = None
        self._modal_md = None
        self._screen: tuple[str, str] | None = None
        self.track: Track | None = None
        self._static: list = []
        self._ref_s = np.zeros(0)
        self._ref_xy = np.zeros((0, 2))
        self._dev_level = -1
        self._last_dev_text = ""
        self._frame = 0
        self._build_dynamic()

    # ------------------------------------------------------------------ the scene
    def _build_dynamic(self) -> None:
        sc = self.server.scene
        one = np.zeros((1, 2, 3), dtype=np.float32)
        self.car = sc.add_box(
            "/car", color=_COL_CAR, dimensions=(1.2, 0.7, 0.1), position=(0, 0, _Z_CAR)
        )
        self.arm = sc.add_line_segments("/arm", one, _COL_ARM, thickness=0.08)
        self.tip = sc.add_icosphere(
            "/tip", radius=0.18, color=_DEV_COLOURS[0], position=(0, 0, _Z_CAR + 0.05)
        )
        self.ref_marker = sc.add_icosphere(
            "/reference", radius=0.26, color=_COL_REF, opacity=0.55, position=(0, 0, _Z_REF)
        )
        self.preview = sc.add_line_segments("/preview", one, _COL_PREVIEW, thickness=0.12)

    def set_track(self, track: Track) -> None:
        """Draw a track (once per session): edges, centre line, faint reference."""
        if self.track is track:
            return
        for h in self._static:
            h.remove()
        samples = track.sample(ds=0.25)
        sc = self.server.scene
        edges = np.concatenate(
            [_segments(samples.left_edge, _Z_ROAD), _segments(samples.right_edge, _Z_ROAD)]
        )
        with self.server.atomic():
            self._static = [
                sc.add_line_segments("/road/edges", edges, _COL_EDGE, thickness=0.08),
                sc.add_line_segments(
                    "/road/centre",
                    _segments(samples.centre, _Z_ROAD, every=2, dash=True),
                    _COL_CENTRE,
                    thickness=0.05,
                ),
                sc.add_line_segments(
                    "/road/reference",
                    _segments(samples.reference, _Z_REF),
                    (120, 80, 50),
                    thickness=0.05,
                ),
            ]
        self._ref_s = samples.s
        self._ref_xy = samples.reference
        self.track = track

    def update(self, snap: Snapshot, *, follow_camera: bool = True) -> None:
        """Move everything to the snapshot's tick: one atomic block (call on one thread)."""
        vx, vy = snap.vehicle
        tx, ty = snap.tip
        rx, ry = snap.reference
        d_m = snap.x[0] if snap.x else 0.0
        level = deviation_level(d_m)
        i0 = int(np.searchsorted(self._ref_s, snap.s))
        speed = self.track.speed if self.track is not None else 1.0
        i1 = int(np.searchsorted(self._ref_s, snap.s + PREVIEW_S * speed))
        pts = self._ref_xy[i0 : max(i1, i0 + 2)]
        with self.server.atomic():
            self.car.position = (vx, vy, _Z_CAR)
            self.car.wxyz = _yaw_wxyz(snap.heading)
            self.arm.points = np.array(
                [[[vx, vy, _Z_CAR + 0.04], [tx, ty, _Z_CAR + 0.04]]], dtype=np.float32
            )
            self.tip.position = (tx, ty, _Z_CAR + 0.05)
            self.ref_marker.position = (rx, ry, _Z_REF)
            if len(pts) >= 2:
                self.preview.points = _segments(pts, _Z_REF + 0.01)
            if level != self._dev_level:
                self._dev_level = level
                self.tip.color = _DEV_COLOURS[level]
        if follow_camera:
            self.follow(snap)
        self._frame += 1
        if self._frame % 5 == 0:
            self.set_deviation(d_m)

    def follow(self, snap: Snapshot, *, clients: list | None = None) -> None:
        """Point every client's camera straight down at the vehicle, road heading up."""
        theta = snap.heading - (snap.x[2] if snap.x else 0.0)  # road heading
        c, s = math.cos(theta), math.sin(theta)
        vx, vy = snap.vehicle
        lx, ly = vx + LOOK_AHEAD_M * c, vy + LOOK_AHEAD_M * s
        for client in clients if clients is not None else self.server.get_clients().values():
            self.aim(client, (lx, ly), (c, s))

    @staticmethod
    def follow_pose(client, pose) -> None:
        """One client's camera for a :class:`~hitl_app.sim.plant.WorldPose`, as :meth:`follow`
        sets it (the sign test projects the drawn tip through it)."""
        theta = float(pose.road_heading)
        c, s = math.cos(theta), math.sin(theta)
        vx, vy = pose.vehicle
        ParticipantView.aim(client, (vx + LOOK_AHEAD_M * c, vy + LOOK_AHEAD_M * s), (c, s))

    @staticmethod
    def aim(client, centre: tuple[float, float], up: tuple[float, float]) -> None:
        """One client's camera: above ``centre`` looking down, screen-up along ``up``."""
        cam = client.camera
        with client.atomic():
            cam.up_direction = (up[0], up[1], 0.0)
            cam.position = (centre[0] - 1e-3 * up[0], centre[1] - 1e-3 * up[1], CAMERA_HEIGHT_M)
            cam.look_at = (centre[0], centre[1], 0.0)

    # ------------------------------------------------------------------ the GUI
    @staticmethod
    def _dev_html(d_m: float | None) -> str:
        if d_m is None:
            return (
                '<div style="font-size:15px;opacity:.7;padding:4px 12px">Deviation: &ndash;</div>'
            )
        col = _DEV_HEX[deviation_level(d_m)]
        return (
            '<div style="font-size:15px;padding:4px 12px">Deviation '
            f'<span style="font-size:26px;font-weight:600;color:{col}">{abs(d_m):.2f} m</span>'
            f" {'left' if d_m > 0 else 'right' if d_m < 0 else ''}</div>"
        )

    def set_deviation(self, d_m: float | None) -> None:
        text = self._dev_html(d_m)
        if text != self._last_dev_text:
            self._last_dev_text = text
            self.deviation.content = text

    def set_label(self, text: str) -> None:
        self.label.content = f"**{text}**"

    def show_screen(self, kind: str | None, detail: str = "") -> None:
        """Show one notice (``SCREENS`` key) over the view, or none (``None``)."""
        if kind is None:
            if self._modal is not None:
                self._modal.close()
            self._modal = self._modal_md = self._screen = None
            return
        title, text = SCREENS[kind]
        # the countdown and the break's time left in large type above the text
        big = kind in ("countdown", "break") and detail
        body = f"## {detail}\n\n{text}" if big else (detail or text)
        if self._screen is not None and self._screen[0] == title and self._modal_md is not None:
            if self._screen[1] != body:
                self._modal_md.content = body
                self._screen = (title, body)
            return
        if self._modal is not None:
            self._modal.close()
        with self.server.gui.add_modal(title) as modal:
            self._modal_md = self.server.gui.add_markdown(body)
        self._modal = modal
        self._screen = (title, body)

    # ------------------------------------------------------------------ clients
    def add_client(self, client, role: str) -> None:
        """Per-browser controls: the slider for the participant, a note for watchers."""
        cam = client.camera
        try:
            cam.fov = CAMERA_FOV
            cam.far = 500.0
            cam.max_orbit_distance = CAMERA_HEIGHT_M
            cam.min_orbit_distance = CAMERA_HEIGHT_M
        except (AttributeError, ValueError):  # older viser: follow() still pins the view
            pass
        centre = (0.0, 0.0)
        if self.track is not None:
            centre = (LOOK_AHEAD_M, 0.0)
        self.aim(client, centre, (1.0, 0.0))
        handles: list = []
        if role == "participant":
            fs = self.full_scale
            slider = client.gui.add_slider(
                "Steer",
                min=-fs,
                max=fs,
                step=fs / 100.0,
                initial_value=0.0,
                marks=((-fs, "left"), (0.0, "0"), (fs, "right")),
            )
            cid = client.client_id

            @slider.on_update
            def _(event) -> None:  # viser's thread pool: record intent only
                self.on_slider(float(slider.value), cid)

            handles.append(slider)
            with self._lock:
                self._sliders[cid] = slider
        else:
            handles.append(
                client.gui.add_markdown(
                    "_You are watching: another browser is the participant's;"
                    " input here is ignored._"
                )
            )
        with self._lock:
            self._client_gui[client.client_id] = handles

    def remove_client(self, client_id: int) -> None:
        with self._lock:
            self._client_gui.pop(client_id, None)
            self._sliders.pop(client_id, None)

    def reset_slider(self) -> None:
        """Centre the participant's slider (between trials)."""
        with self._lock:
            sliders = list(self._sliders.values())
        for s in sliders:
            s.value = 0.0
