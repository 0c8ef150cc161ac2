"""Session logs that open in Foxglove (or Lichtblick) with their panels, and with the scene.

The layout. ``hitl_app/presets/foxglove/layout.json`` is a Foxglove layout: the 3D scene
following the vehicle, the session's events as a log panel, and plots of d_m, d_v and psi, of
u_h and u_a, of the estimate K̂_h against the simulated participant's K_h, and of J_g (each
design's, and the gain in force's). Every session log carries it from its open as the
``foxglove.layout`` metadata record, as the Foxglove SDK's ``MCAPWriter.write_layout`` stores
it (one key, ``""``, whose value is the layout's JSON), and every export writes it beside the
tables as ``foxglove-layout.json`` (Foxglove: Layout -> Import from file).

The scene. A session log holds the world coordinates of every tick (``/track/reference``: the
vehicle, its heading, the tip, the tip's and the vehicle's references) and the config the
track is built from. :func:`write_foxglove_copy` writes a copy of a log, every record as it
was, with two channels more, at the tick rate:

- ``/scene``, ``foxglove.SceneUpdate``: the road (its surface edges and dashed centre line,
  the whole drive, sent at the first tick and every :data:`ROAD_EVERY_S` so that a seek finds
  it), the vehicle (a box, red while it is off the road), the arm (a line from the vehicle to
  the tip), the tip (a blue sphere) and its target (an orange ring), in the frame ``world``;
- ``/tf``, ``foxglove.FrameTransforms``: ``world -> vehicle`` (the 3D panel follows it) and
  ``world -> tip``.

Their JSON schemas are Foxglove's own (``@foxglove/schemas``, shipped beside the layout), so a
viewer knows them; ``tests/test_foxglove.py`` validates every message against them. The
positions are the log's, metres; z is up and 0 on the road.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from hitl_app.errors import LogFormatError
from hitl_app.log.foxglove_layout import LAYOUT_METADATA, layout_json, preset_text
from hitl_app.log.layout import CONFIG_ATTACHMENT
from hitl_app.log.paths import free_path
from hitl_app.log.records import read_raw
from hitl_app.log.recover import copy_records

__all__ = ["ROAD_EVERY_S", "foxglove_schema", "scene_messages", "write_foxglove_copy"]

SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
ROAD_EVERY_S = 10.0
WORLD = "world"
_ROAD_DS_M = 0.5
_BLUE = {"r": 0.09, "g": 0.27, "b": 0.85, "a": 1.0}
_ORANGE = {"r": 0.93, "g": 0.40, "b": 0.05, "a": 1.0}
_DARK = {"r": 0.13, "g": 0.13, "b": 0.13, "a": 1.0}
_RED = {"r": 0.85, "g": 0.10, "b": 0.10, "a": 1.0}
_EDGE = {"r": 0.95, "g": 0.95, "b": 0.95, "a": 1.0}
_GREY = {"r": 0.62, "g": 0.64, "b": 0.67, "a": 1.0}


@cache
def _schema_text(title: str) -> str:
    return preset_text(f"{title.removeprefix('foxglove.')}.json")


def foxglove_schema(title: str) -> dict[str, Any]:
    """Foxglove's JSON schema ``title`` (``foxglove.SceneUpdate``, ``foxglove.FrameTransforms``)."""
    return json.loads(_schema_text(title))


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
    }


def _entity(ns: int, eid: str, **parts: list) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": _time(ns),
        "frame_id": WORLD,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced by the next update of this id
        "frame_locked": False,
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
        entity[kind] = parts.get(kind, [])
    entity["models"] = []
    return entity


def _line(points, color, *, kind: int = 0, thickness: float = 0.08) -> dict[str, Any]:
    # type 0: LINE_STRIP, 2: LINE_LIST (pairs)
    return {
        "type": kind,
        "pose": _pose(0.0, 0.0),
        "thickness": thickness,
        "scale_invariant": False,
        "points": [{"x": float(p[0]), "y": float(p[1]), "z": 0.01} for p in points],
        "color": color,
        "colors": [],
        "indices": [],
    }


def road_update(track, length_m: float, ns: int) -> dict[str, Any]:
    """The road for ``length_m`` of driving as one ``foxglove.SceneUpdate``."""
    samples = track.sample(ds=_ROAD_DS_M, length=length_m)
    centre = samples.centre
    pairs = []  # the dashed centre line: 1.5 m dashes, 1.5 m gaps, as a LINE_LIST
    for i in range(0, len(centre) - 1, 6):
        pairs += [centre[i], centre[min(i + 3, len(centre) - 1)]]
    surface = _line(centre, _GREY, thickness=float(track.road_width))
    surface["points"] = [{**p, "z": 0.0} for p in surface["points"]]
    road = _entity(
        ns,
        "road",
        lines=[
            surface,
            _line(samples.left_edge, _EDGE, thickness=0.12),
            _line(samples.right_edge, _EDGE, thickness=0.12),
            _line(pairs, _EDGE, kind=2, thickness=0.1),
        ],
    )
    return {"deletions": [], "entities": [road]}


def bodies_update(ref: dict[str, Any], ns: int, *, off_road: bool) -> dict[str, Any]:
    """The vehicle, the arm, the tip and its target of one tick (``/track/reference``)."""
    vx, vy = (float(v) for v in ref["vehicle"])
    tx, ty = (float(v) for v in ref["tip"])
    mx, my = (float(v) for v in ref["manipulator_ref"])
    heading = float(ref["heading"])
    cube = {"pose": _pose(vx, vy, 0.3, heading), "size": {"x": 1.6, "y": 0.8, "z": 0.6}}
    vehicle = _entity(ns, "vehicle", cubes=[{**cube, "color": _RED if off_road else _DARK}])
    arm = _entity(ns, "arm", lines=[_line([(vx, vy), (tx, ty)], _DARK, thickness=0.1)])
    tip = _entity(
        ns,
        "tip",
        spheres=[
            {"pose": _pose(tx, ty, 0.2), "size": {"x": 0.3, "y": 0.3, "z": 0.3}, "color": _BLUE}
        ],  # fmt: skip
    )
    ring = [(mx + 0.28 * math.cos(a), my + 0.28 * math.sin(a)) for a in _ANGLES]
    target = _entity(ns, "target", lines=[_line(ring, _ORANGE, thickness=0.07)])
    return {"deletions": [], "entities": [vehicle, arm, tip, target]}


_ANGLES = [2 * math.pi * k / 24 for k in range(25)]


def transforms(ref: dict[str, Any], ns: int) -> dict[str, Any]:
    """``world -> vehicle`` and ``world -> tip`` of one tick, a ``foxglove.FrameTransforms``."""
    out = []
    for child, key, yaw in (("vehicle", "vehicle", float(ref["heading"])), ("tip", "tip", 0.0)):
        x, y = (float(v) for v in ref[key])
        pose = _pose(x, y, 0.0, yaw)
        out.append(
            {
                "timestamp": _time(ns),
                "parent_frame_id": WORLD,
                "child_frame_id": child,
                "translation": pose["position"],
                "rotation": pose["orientation"],
            }
        )
    return {"transforms": out}


def _off_road(ref: dict[str, Any], half_width: float) -> bool:
    dx = float(ref["vehicle"][0]) - float(ref["vehicle_ref"][0])
    dy = float(ref["vehicle"][1]) - float(ref["vehicle_ref"][1])
    return math.hypot(dx, dy) > half_width


def scene_messages(refs, track, duration_s: float) -> Iterator[tuple[str, int, dict]]:
    """``(topic, log_time_ns, message)`` for ``/scene`` and ``/tf`` from a log's
    ``/track/reference`` messages, ``refs``: ``(log_time_ns, payload)`` in log-time order."""
    length = max(track.total_length, track.speed * duration_s) + 10.0
    half = 0.5 * float(track.road_width)
    next_road = -math.inf
    for ns, ref in refs:
        t = float(ref.get("t", 0.0))
        needed = ("vehicle", "tip", "manipulator_ref", "vehicle_ref", "heading")
        if not all(k in ref for k in needed):  # a field dropped as non-finite: no frame
            continue
        if t >= next_road:
            yield SCENE_TOPIC, ns, road_update(track, length, ns)
            next_road = t + ROAD_EVERY_S
        yield SCENE_TOPIC, ns, bodies_update(ref, ns, off_road=_off_road(ref, half))
        yield TF_TOPIC, ns, transforms(ref, ns)


def write_foxglove_copy(path: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write ``STEM.foxglove.mcap`` (in ``out_dir``, default beside the log; never
    overwritten: ``-2``, ``-3``, ... if taken): every record of the log as it was, the
    layout (if the log has none yet) and the scene (module docstring). Return its path.

    Raises
    ------
    LogFormatError
        Not a session log, or one without the config or the references the scene needs.
    """
    from hitl_app.config import validate_config
    from hitl_app.errors import ConfigError
    from hitl_app.sim.track import build_track

    path = Path(path)
    raw = read_raw(path)
    logged = [a.data for a in raw.attachments if a.name == CONFIG_ATTACHMENT]
    try:
        if not logged:
            raise ConfigError(f"{path}: no {CONFIG_ATTACHMENT} attachment")
        config = validate_config(json.loads(logged[0]), source=f"{path}: logged config")
    except (ConfigError, ValueError) as err:
        raise LogFormatError(str(err)) from None
    ref_ids = {cid for cid, c in raw.channels.items() if c.topic == "/track/reference"}
    refs = [(m.log_time, json.loads(m.data)) for m in raw.messages if m.channel_id in ref_ids]
    if not refs:
        raise LogFormatError(f"{path}: no /track/reference messages: no scene to draw")
    track = build_track(config.scenario, config.seed)
    duration = float(config.scenario.duration_s)
    scene = list(scene_messages(refs, track, duration))
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.name
    folder = Path(out_dir) if out_dir is not None else path.parent
    folder.mkdir(parents=True, exist_ok=True)
    target = free_path(folder, f"{stem}.foxglove", ".mcap")
    try:
        _write(target, raw, scene)
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    return target


def _write(target: Path, raw, scene: list[tuple[str, int, dict]]) -> None:

    with open(target, "xb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        has_layout = any(r.name == LAYOUT_METADATA for r in raw.metadata)
        layout = () if has_layout else ((LAYOUT_METADATA, {"": layout_json()}),)
        channel_ids = copy_records(writer, raw, extra_metadata=layout)
        new = {}
        for topic, title in (
            (SCENE_TOPIC, "foxglove.SceneUpdate"),
            (TF_TOPIC, "foxglove.FrameTransforms"),
        ):
            sid = writer.register_schema(title, "jsonschema", _schema_text(title).encode())
            new[topic] = writer.register_channel(topic, "json", sid)
        # the scene's messages merged into the log's in log-time order
        scene_iter = iter(enumerate(scene))
        pending = next(scene_iter, None)

        def add_scene(seq: int, topic: str, ns: int, msg: dict) -> None:
            body = json.dumps(msg, separators=(",", ":")).encode()
            writer.add_message(new[topic], ns, body, ns, seq)

        for m in raw.messages:
            while pending is not None and pending[1][1] <= m.log_time:
                add_scene(pending[0], *pending[1])
                pending = next(scene_iter, None)
            writer.add_message(
                channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence
            )
        while pending is not None:
            add_scene(pending[0], *pending[1])
            pending = next(scene_iter, None)
        writer.finish()
