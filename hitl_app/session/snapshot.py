"""The latest tick of a live session, as the participant's page and the console draw it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hitl_app.sim.plant import WorldPose, world_pose

__all__ = ["Snapshot", "drawn_pose", "pose_fields"]


@dataclass
class Snapshot:
    """The latest tick, for display: plain values, replaced whole each tick."""

    k: int = 0
    t: float = 0.0
    s: float = 0.0
    x: tuple = (0.0, 0.0, 0.0)
    u_h: float = 0.0
    u_a: float = 0.0
    K_h_hat: tuple = ()
    K_a: tuple = ()
    q_a: tuple = ()
    q_h_hat: tuple = ()
    eig_real: tuple = ()
    device: str = ""
    flags: tuple = ()
    vehicle: tuple = (0.0, 0.0)
    heading: float = 0.0
    tip: tuple = (0.0, 0.0)
    reference: tuple = (0.0, 0.0)
    centre: tuple = (0.0, 0.0)  # the road's centre point at s (the participant's camera)
    road_heading: float = 0.0  # the road tangent's angle at s, rad
    off_road: bool = False  # the vehicle's centre is beyond a road edge (|d_v| > width / 2)
    # what the participant's page draws: a live tick's snapshot leaves as soon as the state
    # the tick produced exists, so its pose fields (vehicle, heading, tip, reference, centre,
    # road_heading) are of that state, x_{k+1} at s_{k+1}, and these are its d's, off-road
    # state and arc length (empty / None: the pose fields are of x above)
    drawn_x: tuple = ()
    drawn_off_road: bool | None = None
    drawn_s: float | None = None
    input_seq: int = -1  # the page's number of the newest input this tick took in (-1: none)
    jitter_ms: float = 0.0
    compute_ms: float = 0.0
    state: str = "created"  # created, running, paused, ended


def pose_fields(pose: WorldPose) -> dict:
    """A :class:`~hitl_app.sim.plant.WorldPose` as the snapshot's pose fields (vehicle,
    heading, tip, reference, centre, road_heading)."""
    return {
        "vehicle": tuple(pose.vehicle),
        "heading": float(pose.vehicle_heading),
        "tip": tuple(pose.tip),
        "reference": tuple(pose.reference),
        "centre": tuple(pose.centre),
        "road_heading": float(pose.road_heading),
    }


def drawn_pose(track, t_next: float, x_next: np.ndarray) -> dict:
    """A live snapshot's pose fields and ``drawn_*``: the state the tick produced, at the
    next tick's time ``t_next`` (what the participant's page draws)."""
    s_next = track.arc_length(t_next)
    return {
        **pose_fields(world_pose(track, s_next, x_next)),
        "drawn_x": tuple(x_next),
        "drawn_off_road": abs(float(x_next[1])) > 0.5 * track.road_width,
        "drawn_s": float(s_next),
    }
