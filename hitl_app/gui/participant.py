"""The participant's view: a viser server showing the track from above, and the page around it.

The participant's page is the page server's wrapper page (``static/participant.html``): the
scene is viser's canvas alone in a frame (:mod:`hitl_app.gui.viewer`: no developer panel,
settings or scene tree, nothing clickable), and the page draws the rest from the messages
this class builds (:meth:`ParticipantView.page_state`, sent by the app): the block label,
the deviation readout, an off-road banner, a legend, the steering control of the session's
device (a slider across the bottom that springs back to 0 on release, or the keys, or the
stick) and one screen at a time: instructions, countdown, pause, break, end, waiting.

The scene, bright and high contrast for a projector:

- the road to scale, top-down: a grey surface with white edges and a dashed centre line;
- the vehicle (a dark box, red while it is off the road), the manipulator arm (a line from
  the vehicle to its tip), the tip (a blue disc ringed in black), the tip's target (an orange
  ring) and the target's next :data:`PREVIEW_S` seconds (an orange line from the ring's edge);
- the ground is the page's own background (``static/view.css``).

The camera is set from the server per client: straight down from :data:`CAMERA_HEIGHT_M`
with a narrow field of view, screen-up along the ROAD's heading, centred a little ahead on
the road's centre line: it follows the road, not the vehicle, so a vehicle that leaves the
road is seen leaving it. The road's left normal is screen-left: ``d_m > 0`` is drawn left of
the target (the sign convention, :mod:`hitl_app.sim.plant`). Orbit distance is pinned and
any orbiting is undone by the next camera update.

One tick, one frame. All scene updates of a tick go in one ``server.atomic()`` block and are
flushed at once (``server.flush()``): viser sends them as one websocket message, and the
client applies a message's updates in one frame. Per tick only transforms change (the
vehicle's pose, the tip, its ring, the target, the pieces of the arm and of the preview, the
tick marker), plus 3 camera messages per client; no mesh or line set is rebuilt: the arm and
the preview are laid from pieces of fixed geometry (:data:`ARM_PIECE_M`,
:data:`PREVIEW_PIECE_M`). The tick marker (:data:`TICK_NODE`, an empty frame at
``(tick, input seq, run)``) lets the page's frame stamp the animation frame that draws a tick
(:mod:`hitl_app.gui.viewer`). The readout and the off-road banner travel with the tick's
number and the page shows them when its frame draws that tick. ``run`` counts the tracks
shown (:attr:`TrackScene.run`, one per session): a session's ticks start again at 0, and the
page drops what it still held of the session before (ticks that arrived but were never drawn)
instead of waiting for ticks that never come.

The direct viser URL (``view only``) still shows viser's panel with the label, the readout
and the screens as modals, for an experimenter watching.

Nothing here computes the controller: it draws :class:`~hitl_app.session.snapshot.Snapshot`
and the :class:`~hitl_app.sim.track.Track`'s polylines.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np
import viser

from hitl_app.gui.wording import instructions_text
from hitl_app.session.snapshot import Snapshot, pose_fields
from hitl_app.sim.plant import world_pose
from hitl_app.sim.track import Track

__all__ = ["INSTRUCTIONS", "SCREENS", "ParticipantView", "TrackScene"]

#: The road's edges and centre line as thin triangle meshes (False: viser's line segments,
#: about half the frame rate in software WebGL; ``hitl-app bench --only gui`` measures both).
ROAD_LINES_AS_MESHES = True
PREVIEW_S = 3.0  # seconds of the reference ahead shown brightly
PREVIEW_PIECE_M = 0.15  # the preview is drawn as pieces of this length (fixed geometry)
PREVIEW_PIECES = 48  # enough for 3 s at 2.4 m/s; a faster track's preview is shorter
ARM_PIECE_M = 0.3  # the arm is drawn as pieces of this length (fixed geometry)
ARM_PIECES = 30  # up to 9 m from the tip back to the vehicle
REF_RING_M = 0.3  # the target ring's radius
TICK_NODE = "/hitl_tick"  # the tick marker (see TrackScene.build)
CAMERA_HEIGHT_M = 30.0
CAMERA_FOV = math.radians(16.0)  # vertical: about 8.4 m of road across the view height
LOOK_AHEAD_M = 2.0  # the view centre lies this far ahead on the road's centre line
DEV_OK_M = 0.1
DEV_WARN_M = 0.3
_Z_ROAD, _Z_LINE, _Z_REF, _Z_CAR = 0.0, 0.01, 0.03, 0.06

_COL_ROAD = (150, 156, 164)  # lit from above it shows as a mid grey
_COL_EDGE = (255, 255, 255)
_COL_CENTRE = (250, 250, 250)
_COL_REF = (240, 90, 0)
_COL_CAR = (43, 43, 43)
_COL_CAR_OFF = (200, 16, 46)
_COL_ARM = (30, 30, 30)
_COL_TIP = (23, 70, 209)
_NO_SHADOW = {"cast_shadow": False, "receive_shadow": False}
_DEV_HEX = ("#0a6b1f", "#8a5a00", "#b3001b")

WAITING = "Please wait: the experimenter starts the next trial."
INSTRUCTIONS = instructions_text("slider")  # the conductor passes the session's own
# kind -> (title, text, button); the app adds the details (time left, the block's name)
SCREENS = {
    "instructions": ("How the task works", INSTRUCTIONS, "Start"),
    "countdown": ("Get ready", "", None),
    "paused": ("Paused", "The session is paused.", None),
    "away": (
        "Paused",
        "The session paused while this page was hidden or closed. It goes on when you are back.",
        None,
    ),
    "break": ("Break", "Take a short break. The next trial starts after it.", None),
    "end": ("Thank you", "This trial is over. Please wait for the experimenter.", None),
    "done": ("Thank you", "The study is over. Thank you for taking part.", None),
    "waiting": ("Please wait", "The experimenter starts the next part soon.", None),
    # before the server has said anything (the page has just connected)
    "welcome": ("Welcome", "The task appears in a moment.", None),
}
COUNTDOWN_HINT = "Get ready: keep the blue dot on the orange ring."
_OVER = ("countdown", "paused", "away")  # screens that let the scene show through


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


def _band(points: np.ndarray, width: float, z: float, *, every: int = 1, dash: bool = False):
    """A polyline (N, 2) drawn ``width`` wide as a triangle mesh at height ``z`` (vertices,
    faces); ``dash`` keeps every other piece. The road's lines as meshes, not viser's line
    segments: a world-unit line is drawn twice (a core and an antialiasing fringe) with a
    per-fragment distance test, and a software renderer spends most of a frame on them."""
    p = np.asarray(points, dtype=np.float64)[::every]
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) * (0.5 * width)
    a, b = p[:-1], p[1:]
    na, nb = n[:-1], n[1:]
    keep = np.arange(len(a))
    if dash:
        keep = keep[::2]
    quads = np.stack([a - na, a + na, b + nb, b - nb], axis=1)[keep]  # (M, 4, 2)
    v = np.empty((len(quads) * 4, 3), dtype=np.float32)
    v[:, :2] = quads.reshape(-1, 2)
    v[:, 2] = z
    i = np.arange(len(quads), dtype=np.uint32)[:, None] * 4
    faces = np.concatenate([i + [0, 1, 2], i + [0, 2, 3]]).astype(np.uint32)
    return v, faces


def _quad(length: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat piece from the origin along +x, ``length`` long and ``width`` wide (vertices,
    faces): the fixed geometry of the arm and the preview, placed by transforms."""
    h = 0.5 * width
    v = np.array([[0, -h, 0], [length, -h, 0], [length, h, 0], [0, h, 0]], dtype=np.float32)
    return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)


def _ring(radius: float, n: int = 28) -> np.ndarray:
    """A circle around the origin as line segments (n, 2, 3)."""
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    pts = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    return _segments(pts, 0.0)


def _strip(left: np.ndarray, right: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The road surface between two edges (N, 2) as a triangle mesh (vertices, faces)."""
    n = left.shape[0]
    v = np.empty((2 * n, 3), dtype=np.float32)
    v[0::2, :2], v[1::2, :2], v[:, 2] = left, right, z
    i = np.arange(n - 1, dtype=np.uint32) * 2
    faces = np.concatenate(
        [np.stack([i, i + 1, i + 2], axis=1), np.stack([i + 1, i + 3, i + 2], axis=1)]
    )
    return v, faces


def _lead_in(track: Track, samples, metres: float = 12.0):
    """Left edge, right edge and centre line with a straight road of ``metres`` before the
    start (the view shows the road behind the vehicle from the first tick)."""
    cx, cy, theta = track.frame(0.0)
    t = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-t[1], t[0]])
    back = -np.linspace(metres, 0.25, int(metres / 0.25))[:, None] * t + np.array([cx, cy])
    half = 0.5 * track.road_width
    return (
        np.concatenate([back + half * n, samples.left_edge]),
        np.concatenate([back - half * n, samples.right_edge]),
        np.concatenate([back, samples.centre]),
    )


def _pieces_back(tip, base, length: float, most: int) -> list[tuple[float, float, float]]:
    """Pieces of ``length`` (each from its (x, y) along its angle) that cover the line from
    ``base`` to ``tip`` exactly at the tip's end: laid from the tip back, the last one
    ending at the base (overlapping the one before); at most ``most`` of them."""
    dx, dy = tip[0] - base[0], tip[1] - base[1]
    d = math.hypot(dx, dy)
    if d < 1e-9:
        return []
    ux, uy = dx / d, dy / d
    a = math.atan2(dy, dx)
    n = min(max(1, math.ceil(d / length)), most)
    out = []
    for i in range(n):
        back = min((i + 1) * length, max(d, length))  # the piece's start, from the tip
        out.append((tip[0] - back * ux, tip[1] - back * uy, a))
    return out


def _yaw_wxyz(theta: float) -> tuple[float, float, float, float]:
    return (math.cos(0.5 * theta), 0.0, 0.0, math.sin(0.5 * theta))


def shown_state(snap: Snapshot) -> tuple[float, bool, float]:
    """What the participant sees of a snapshot: (d_m, off road, s) of the state it draws
    (a live session's snapshot draws the state its tick produced, ``drawn_*``; one without
    them, the tick's own)."""
    d_m = snap.drawn_x[0] if snap.drawn_x else (snap.x[0] if snap.x else 0.0)
    off = snap.off_road if snap.drawn_off_road is None else snap.drawn_off_road
    s = snap.s if snap.drawn_s is None else snap.drawn_s
    return float(d_m), bool(off), float(s)


def deviation_level(d_m: float) -> int:
    """0 (ok), 1 (warn) or 2 (off) for a deviation ``d_m`` in metres."""
    a = abs(d_m)
    return 0 if a < DEV_OK_M else 1 if a < DEV_WARN_M else 2


class TrackScene:
    """The participant's viser scene (the module's *scene* and *camera*), its one definition
    (the replay view draws a log with it, :mod:`hitl_app.gui.replay_view`): the server's
    lights and axes, set here; the road, drawn once per session by :meth:`set_track`; the
    vehicle, arm, tip, target ring and preview, moved every tick in one atomic block by
    :meth:`move`; and each client's camera, straight down at the road ahead
    (:meth:`follow`, :meth:`aim`). :attr:`frames` counts the frames drawn."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        server.scene.set_up_direction("+z")
        server.scene.world_axes.visible = False
        # a flat top-down view needs no shadows and no image-based lighting; without them
        # a software renderer (no GPU) draws several times more frames a second
        server.scene.configure_default_lights(True, cast_shadow=False)
        server.scene.configure_environment_map(None)
        self.track: Track | None = None
        self._length: float | None = None
        self._static: list = []
        self._ref_s = np.zeros(0)
        self._ref_xy = np.zeros((0, 2))
        self._ref_len = np.zeros(0)
        self.sent_at: dict[int, float] = {}  # tick -> perf_counter after its update's flush
        self.run = 0  # tracks shown (set_track): the tick marker's third coordinate
        self._off = False
        self.frames = 0
        self.build()

    def build(self) -> None:
        """(Re)create the moving nodes: vehicle, arm, tip and its ring, target, preview, and
        the tick marker. Every one is fixed geometry: a tick moves them (positions and
        orientations), it never rebuilds a mesh or a line set."""
        sc = self.server.scene
        self.car = sc.add_box(
            "/car", color=_COL_CAR, dimensions=(1.2, 0.7, 0.1), position=(0, 0, _Z_CAR),
            **_NO_SHADOW,
        )  # fmt: skip
        # the arm: pieces of ARM_PIECE_M along the x axis, laid end to end from the tip back
        # to the vehicle each tick (hidden under the vehicle where they overlap it); thin
        # quads, not line segments: a software renderer draws a mesh's few pixels cheaply
        self.arm = self._pieces("/arm", ARM_PIECE_M, 0.07, _COL_ARM, ARM_PIECES)
        # the rings stay line segments (unlit: the colour the robot test reads is the
        # colour given; 28 segments each, a small part of a frame)
        self.ref_marker = sc.add_line_segments(
            "/reference", _ring(REF_RING_M), _COL_REF, thickness=0.09, position=(0, 0, _Z_REF)
        )
        self.tip = sc.add_icosphere(
            "/tip", radius=0.17, color=_COL_TIP, position=(0, 0, _Z_CAR + 0.05), **_NO_SHADOW
        )
        self.tip_ring = sc.add_line_segments(
            "/tip_ring", _ring(0.19), (0, 0, 0), thickness=0.05, position=(0, 0, _Z_CAR + 0.2)
        )
        self.preview = self._pieces("/preview", PREVIEW_PIECE_M, 0.1, _COL_REF, PREVIEW_PIECES)
        self._shown = {"arm": 0, "preview": 0}
        # the tick marker: an empty frame whose position is (tick, input seq, run); the
        # page's frame reads it to stamp the frame that draws the tick (static/view-probe.js)
        self.marker = sc.add_frame(
            TICK_NODE, show_axes=False, position=(-1.0, -1.0, float(self.run))
        )

    def set_track(self, track: Track, duration_s: float | None = None) -> None:
        """Draw a track (once per session) for ``duration_s`` of driving (default the
        track's own; a longer session drives on, lap after lap), and the start pose, as a
        new :attr:`run` (its ticks are numbered from 0 again)."""
        self.run += 1
        self.sent_at = {}
        length = track.total_length if duration_s is None else track.speed * duration_s
        length = max(length, track.total_length)
        if self.track is not track or self._length != length:
            for h in self._static:
                h.remove()
            samples = track.sample(ds=0.25, length=length + 2 * CAMERA_HEIGHT_M * 0.3)
            sc = self.server.scene
            left, right, centre = _lead_in(track, samples)
            verts, faces = _strip(left, right, _Z_ROAD)
            with self.server.atomic():
                self._static = [
                    sc.add_mesh_simple(
                        "/road/surface", verts, faces, color=_COL_ROAD, side="double",
                        **_NO_SHADOW,
                    ),
                    *self._road_lines(left, right, centre),
                ]  # fmt: skip
            self._ref_s = samples.s
            self._ref_xy = samples.reference
            seg = np.hypot(*np.diff(samples.reference, axis=0).T)
            self._ref_len = np.concatenate([[0.0], np.cumsum(seg)])  # along the polyline, m
            self.track = track
            self._length = length
        self.show_start(track)

    def add_client(self, client) -> None:
        """One browser's camera: pinned at :data:`CAMERA_HEIGHT_M`, aimed at the start."""
        cam = client.camera
        try:
            cam.fov = CAMERA_FOV
            cam.far = 500.0
            cam.max_orbit_distance = CAMERA_HEIGHT_M
            cam.min_orbit_distance = CAMERA_HEIGHT_M
        except (AttributeError, ValueError):  # older viser: follow() still pins the view
            pass
        if self.track is not None:
            pose = world_pose(self.track, 0.0, np.zeros(3))
            self.follow_pose(client, pose)
        else:
            self.aim(client, (LOOK_AHEAD_M, 0.0), (1.0, 0.0))

    def _road_lines(self, left, right, centre) -> list:
        sc = self.server.scene
        if not ROAD_LINES_AS_MESHES:  # viser's line segments (the bench's baseline)
            edges = np.concatenate([_segments(left, _Z_LINE), _segments(right, _Z_LINE)])
            return [
                sc.add_line_segments("/road/edges", edges, _COL_EDGE, thickness=0.16),
                sc.add_line_segments(
                    "/road/centre", _segments(centre, _Z_LINE, every=3, dash=True),
                    _COL_CENTRE, thickness=0.07,
                ),
            ]  # fmt: skip
        lv, lf = _band(left, 0.16, _Z_LINE)
        rv, rf = _band(right, 0.16, _Z_LINE)
        cv, cf = _band(centre, 0.07, _Z_LINE, every=3, dash=True)
        edges_v = np.concatenate([lv, rv])
        edges_f = np.concatenate([lf, rf + len(lv)])
        return [
            sc.add_mesh_simple("/road/edges", edges_v, edges_f, color=_COL_EDGE, side="double",
                               **_NO_SHADOW),
            sc.add_mesh_simple("/road/centre", cv, cf, color=_COL_CENTRE, side="double",
                               **_NO_SHADOW),
        ]  # fmt: skip

    def show_start(self, track: Track, x0: np.ndarray | None = None) -> None:
        """Everything where it is before the first tick (``x0``, zero by default: the tip on
        its target, the vehicle on the centre line)."""
        pose = world_pose(track, 0.0, np.zeros(3) if x0 is None else np.asarray(x0, float))
        snap = Snapshot(
            k=-1,  # before the first tick
            x=tuple(np.zeros(3) if x0 is None else x0),
            **pose_fields(pose),
        )
        self.move(snap)

    def move(self, snap: Snapshot, *, follow_camera: bool = True) -> None:
        """Move everything to the snapshot's tick: one atomic block for the scene, one per
        client for its camera, then an explicit flush, so that the tick leaves at once and
        its parts are applied together (call on one thread)."""
        vx, vy = snap.vehicle
        tx, ty = snap.tip
        rx, ry = snap.reference
        arm = _pieces_back((tx, ty), (vx, vy), ARM_PIECE_M, ARM_PIECES)
        preview = self._preview_pieces(snap)
        with self.server.atomic():
            self.car.position = (vx, vy, _Z_CAR)
            self.car.wxyz = _yaw_wxyz(snap.heading)
            self._place(self.arm, arm, _Z_CAR + 0.04, "arm")
            self.tip.position = (tx, ty, _Z_CAR + 0.05)
            self.tip_ring.position = (tx, ty, _Z_CAR + 0.2)
            self.ref_marker.position = (rx, ry, _Z_REF)
            self._place(self.preview, preview, _Z_REF - 0.01, "preview")
            off = shown_state(snap)[1]
            if off != self._off:
                self._off = off
                self.car.color = _COL_CAR_OFF if off else _COL_CAR
            self.marker.position = (float(snap.k), float(snap.input_seq), float(self.run))
        if follow_camera:
            self.follow(snap)
        self.server.flush()  # the scene's block: viser's broadcast buffer only
        self.sent_at[snap.k] = time.perf_counter()
        if len(self.sent_at) > 4096:
            for k in list(self.sent_at)[:2048]:
                del self.sent_at[k]
        self.frames += 1

    def _pieces(self, name: str, length: float, width: float, color, n: int) -> list:
        """``n`` hidden quads of ``length`` x ``width`` (``name/0``, ...), laid by
        :meth:`_place` each tick."""
        v, f = _quad(length, width)
        return [
            self.server.scene.add_mesh_simple(f"{name}/{i}", v, f, color=color, side="double",
                                              visible=False, **_NO_SHADOW)
            for i in range(n)
        ]  # fmt: skip

    def _place(self, handles: list, pieces: list, z: float, name: str) -> None:
        """Lay pieces of fixed geometry: ``pieces`` is a list of (x, y, angle); the rest of
        ``handles`` is hidden (a visibility message only when the count changes)."""
        n = len(pieces)
        for h, (x, y, a) in zip(handles, pieces, strict=False):
            h.position = (x, y, z)
            h.wxyz = _yaw_wxyz(a)
        was = self._shown[name]
        if n != was:
            for i in range(min(n, was), max(n, was)):
                handles[i].visible = i < n
            self._shown[name] = n

    def _preview_pieces(self, snap: Snapshot) -> list[tuple[float, float, float]]:
        """The target's next :data:`PREVIEW_S` seconds as pieces of :data:`PREVIEW_PIECE_M`
        along the reference polyline, from the target ring's edge on."""
        if len(self._ref_len) < 2:
            return []
        speed = self.track.speed if self.track is not None else 1.0
        s0 = shown_state(snap)[2]
        l0, l1 = np.interp([s0, s0 + PREVIEW_S * speed], self._ref_s, self._ref_len)
        l0 += REF_RING_M
        n = min(int((l1 - l0) // PREVIEW_PIECE_M), PREVIEW_PIECES)
        if n <= 0:
            return []
        ls = l0 + PREVIEW_PIECE_M * np.arange(n + 1)
        xs = np.interp(ls, self._ref_len, self._ref_xy[:, 0])
        ys = np.interp(ls, self._ref_len, self._ref_xy[:, 1])
        ang = np.arctan2(np.diff(ys), np.diff(xs))
        return [(float(xs[i]), float(ys[i]), float(ang[i])) for i in range(n)]

    def follow(self, snap: Snapshot, *, clients: list | None = None) -> None:
        """Point every client's camera straight down at the road ahead, road heading up."""
        theta = snap.road_heading
        c, s = math.cos(theta), math.sin(theta)
        cx, cy = snap.centre
        for client in clients if clients is not None else self.server.get_clients().values():
            self.aim(client, (cx + LOOK_AHEAD_M * c, cy + LOOK_AHEAD_M * s), (c, s))
            # the camera goes in the client's own buffer, which server.flush() leaves to
            # viser's window (up to 1/60 s after the client's last message: two ticks drawn
            # close together, as on a busy machine, sent the second's camera after its scene)
            client.flush()

    @staticmethod
    def follow_pose(client, pose) -> None:
        """One client's camera for a :class:`~hitl_app.sim.plant.WorldPose`, as :meth:`follow`
        sets it (the sign test projects the drawn tip through it)."""
        theta = float(pose.road_heading)
        c, s = math.cos(theta), math.sin(theta)
        cx, cy = pose.centre
        TrackScene.aim(client, (cx + LOOK_AHEAD_M * c, cy + LOOK_AHEAD_M * s), (c, s))

    @staticmethod
    def aim(client, centre: tuple[float, float], up: tuple[float, float]) -> None:
        """One client's camera: above ``centre`` looking down, screen-up along ``up``."""
        cam = client.camera
        with client.atomic():
            cam.up_direction = (up[0], up[1], 0.0)
            cam.position = (centre[0] - 1e-3 * up[0], centre[1] - 1e-3 * up[1], CAMERA_HEIGHT_M)
            cam.look_at = (centre[0], centre[1], 0.0)


class ParticipantView:
    """The participant's viser server, what it draws, and the wrapper page's state.

    Parameters
    ----------
    server : viser.ViserServer
        A server of its own (the console has another).
    is_participant : callable (client_id) -> bool
        Whether a viser client is the participant's.
    on_page : callable (message: dict) -> None, optional
        Sends a message to the wrapper pages (any thread: the app hands it to its loop):
        ``{"type": "page", ...}`` when what the page shows changes, ``{"type": "dev", ...}``
        with the readout of every tick drawn (and its tick ``k``).
    full_scale : float, optional
        The slider's range ``[-full_scale, full_scale]`` in device units.
    slider_spring : bool, optional
        Whether the page's slider springs back to 0 when released.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        is_participant: Callable[[int], bool],
        on_page: Callable[[dict], None] | None = None,
        full_scale: float = 1.0,
        slider_spring: bool = True,
    ) -> None:
        self.server = server
        self.is_participant = is_participant
        self.on_page = on_page or (lambda msg: None)
        self._lock = threading.Lock()
        self._client_gui: dict[int, list] = {}
        server.gui.configure_theme(
            show_share_button=False, show_logo=False, dark_mode=False, control_width="medium"
        )
        server.gui.set_panel_label("Participant view (experimenter)")
        self.label = server.gui.add_markdown(f"**{WAITING}**")
        self.deviation = server.gui.add_html(self._dev_html(None))
        self._modal = None
        self._modal_md = None
        self._screen: tuple[str, str] | None = None
        self._last_dev_text = ""
        self.state: dict = {
            "type": "page",
            "label": WAITING,
            "screen": self._screen_msg("welcome", ""),
            "device": "none",
            "slider": {"full_scale": float(full_scale), "spring": bool(slider_spring)},
        }
        self.scene = TrackScene(server)
        """The road, the vehicle and the cameras."""

    # class attributes, not methods: the camera of one client, as the scene sets it
    follow_pose = staticmethod(TrackScene.follow_pose)
    aim = staticmethod(TrackScene.aim)

    def set_track(self, track: Track, duration_s: float | None = None) -> None:
        """Draw a track (once per session) for ``duration_s`` of driving (default the
        track's own; a longer session drives on, lap after lap), and the start pose."""
        self.scene.set_track(track, duration_s)

    def update(self, snap: Snapshot, *, follow_camera: bool = True, readout: bool = True) -> None:
        """Draw the snapshot's tick (:meth:`TrackScene.move`) and, with ``readout``, send the
        page the deviation and the off-road state of the same state, with the tick: the
        page shows them when its frame draws that tick (``static/page.js``)."""
        self.scene.move(snap, follow_camera=follow_camera)
        d_m, off, _ = shown_state(snap)
        frame = self.scene.frames
        if readout:
            self.on_page(
                {"type": "dev", "d_m": d_m, "off_road": off, "k": int(snap.k),
                 "run": self.scene.run}
            )  # fmt: skip
        if readout and frame % 5 == 0:
            self.set_deviation(d_m)

    # ------------------------------------------------------------------ the wrapper page
    def page_state(self) -> dict:
        """What the wrapper page shows now (a new page gets it on connect)."""
        with self._lock:
            return dict(self.state)

    def _page(self, **changes) -> None:
        with self._lock:
            self.state.update(changes)
            msg = dict(self.state)
        self.on_page(msg)

    def set_device(self, device: str) -> None:
        """The session's input device, as the page's controls show it."""
        self._page(device=device)

    def set_slider(self, full_scale: float, spring: bool) -> None:
        """The session's slider: its range ``[-full_scale, full_scale]`` and whether it
        springs back to 0 on release (``InputConfig.full_scale``, ``slider_spring``)."""
        self._page(slider={"full_scale": float(full_scale), "spring": bool(spring)})

    @staticmethod
    def _screen_msg(kind: str, detail: str, text: str | None = None) -> dict:
        title, default, button = SCREENS[kind]
        body = default if text is None else text
        if kind == "countdown":  # "Trial 1 of 2 starts in" / 3 / get ready
            return {"title": body or title, "big": detail, "text": COUNTDOWN_HINT, "over": True}
        if kind == "break":
            return {"title": title, "big": detail, "text": body}
        return {
            "title": title,
            "text": detail or body,
            "button": button,
            "left": kind == "instructions",
            "over": kind in _OVER,
        }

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
        if d_m is None:
            self.on_page({"type": "dev", "d_m": None, "off_road": False, "k": -1})
        text = self._dev_html(d_m)
        if text != self._last_dev_text:
            self._last_dev_text = text
            self.deviation.content = text

    def set_label(self, text: str) -> None:
        self.label.content = f"**{text}**"
        self._page(label=text)

    def show_screen(self, kind: str | None, detail: str = "", text: str | None = None) -> None:
        """Show one screen (``SCREENS`` key) on the page and over the viser view, or none
        (``None``). ``detail``: the countdown's number or the break's time left (large), or
        a text instead of the default; ``text``: the body (the study's instructions)."""
        if kind is None:
            if self._modal is not None:
                self._modal.close()
            self._modal = self._modal_md = self._screen = None
            if self.state["screen"] is not None:
                self._page(screen=None)
            return
        msg = self._screen_msg(kind, detail, text)
        if msg != self.state["screen"]:
            self._page(screen=msg)
        title = msg["title"]
        # the countdown and the break's time left in large type above the text
        body = f"## {msg['big']}\n\n{msg['text']}" if msg.get("big") else msg["text"]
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

    def show_form(self, msg: dict, markdown: str) -> None:
        """A questionnaire item full screen on the page (``msg``:
        :func:`hitl_app.gui.questionnaire.form_screen`), read only as a modal on the direct
        viser view (``markdown``)."""
        if msg != self.state["screen"]:
            self._page(screen=msg)
        if self._modal is not None:
            self._modal.close()
        with self.server.gui.add_modal(msg["title"]) as modal:
            self._modal_md = self.server.gui.add_markdown(markdown)
        self._modal = modal
        self._screen = (msg["title"], markdown)

    # ------------------------------------------------------------------ clients
    def add_client(self, client, role: str) -> None:
        """Per-browser setup: the camera; a note for watchers of the direct viser view."""
        self.scene.add_client(client)
        handles: list = []
        if role != "participant":
            handles.append(
                client.gui.add_markdown(
                    "_You are watching: another browser is the participant's;"
                    " input here is ignored._"
                )
            )
        with self._lock:
            self._client_gui[client.client_id] = handles

    def now_watching(self, client_id: int) -> None:
        """Browser ``client_id`` was the participant's and a newer page with the link took
        the role: it is told that it only watches from now on."""
        client = self.server.get_clients().get(client_id)
        if client is None:
            return
        with self._lock:
            handles = self._client_gui.setdefault(client_id, [])
            if handles:
                return
        handles.append(
            client.gui.add_markdown(
                "_You are watching now: a newer page with the participant's link took over;"
                " input here is ignored._"
            )
        )

    def remove_client(self, client_id: int) -> None:
        with self._lock:
            self._client_gui.pop(client_id, None)
