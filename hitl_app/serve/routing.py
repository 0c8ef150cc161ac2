"""Where the participant's pages' messages go: through the presence gate to the session.

:class:`Router` takes the viser view's connects and disconnects and the page server's
socket events (gamepad, keys, slider, visibility, the instructions' Start, questionnaire
answers), on the app's
loop. Input from the participant's socket goes straight to the session (stamped with its
arrival); a watcher's is ignored (one note). It keeps each socket's last values for the
console's device test, and tells the pages the running session's device.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Coroutine
from typing import Any

from hitl_app.config import PERSON_DEVICES
from hitl_app.gui.wording import wrong_device_hint
from hitl_app.serve.conductor import Conductor
from hitl_app.serve.state import ServeState
from hitl_app.session.steering import steering_of

__all__ = ["HINT_EVERY_S", "Router", "WATCHER_NOTE_EVERY_S"]

#: Watchers' connects and disconnects within this many seconds make one note.
WATCHER_NOTE_EVERY_S = 1.0
HINT_EVERY_S = 5.0  # the wrong device's hint and log event, at most this often per page


class Router:
    """The pages' events to the conductor and the session (every method on the loop but
    :meth:`page_send`).

    Parameters
    ----------
    conductor : Conductor
    presence : hitl_app.gui.presence.Presence
    ui : callable (fn, *args)
        Queue a viser call for the display thread.
    post : callable (fn)
        Run ``fn`` on the loop, from any thread.
    spawn : callable (coroutine)
        Run a coroutine as a task on the loop.
    """

    def __init__(
        self,
        conductor: Conductor,
        presence,
        *,
        ui: Callable[..., None],
        post: Callable[[Callable[[], None]], None],
        spawn: Callable[[Coroutine], None],
    ) -> None:
        self.c, self.presence = conductor, presence
        self.ui, self.post, self.spawn = ui, post, spawn
        self.sockets: dict[int, dict[str, Any]] = {}  # connection -> device-test state
        self.arrivals: dict[int, float] = {}  # input seq -> its first arrival (perf_counter)
        self._ignored: set[tuple[str, int]] = set()
        self._hinted: dict[int, float] = {}  # socket -> when its wrong-device hint was shown
        self.side = None  # the PageServer and the ParticipantView, once they are up
        self.participant = None
        self._watchers_joined = self._watchers_left = 0
        self._watcher_timer: asyncio.TimerHandle | None = None
        conductor.watchers.append(self._changed)

    def _changed(self, old: ServeState, new: ServeState) -> None:
        if new.device != old.device and self.side is not None:
            self.spawn(self.side.send_all({"type": "device", "device": new.device}))

    def page_send(self, msg: dict) -> None:
        """The participant view's message to the wrapper pages (any thread)."""
        if self.side is not None:
            self.post(lambda: self.spawn(self.side.send_all(msg)))

    # ------------------------------------------------------------------ viser clients
    def view_connect(self, client, token_role: str | None) -> None:
        was = self.presence.view.participant
        role = self.presence.view_connect(client.client_id, claim=token_role == "participant")
        self.ui(self.participant.add_client, client, role)
        if role == "watcher" and token_role == "watcher":
            self._watcher_event(joined=1)
            return
        self.c.note(f"participant view: browser {client.client_id} connected as {role}")
        if role == "participant" and was is not None:
            self.c.note(
                f"participant view: browser {was} only watches now (a newer page with the link)"
            )
            self.ui(self.participant.now_watching, was)  # and that page is told so
        if role == "participant":
            self.c.participant_connected()

    def view_disconnect(self, client) -> None:
        cid = client.client_id
        displaced = cid in self.presence.view.claimants
        role = self.presence.view_disconnect(cid)
        self.ui(self.participant.remove_client, cid)
        if role == "watcher" and not displaced:
            self._watcher_event(left=1)
        elif role is not None:
            self.c.note(f"participant view: browser {cid} ({role}) disconnected")

    def _watcher_event(self, *, joined: int = 0, left: int = 0) -> None:
        """Watchers' connects and disconnects: one note (one event in the running
        session's log) for all of them within :data:`WATCHER_NOTE_EVERY_S`, not one each."""
        self._watchers_joined += joined
        self._watchers_left += left
        if self._watcher_timer is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop (a test calling in directly): at once
            self._flush_watchers()
            return
        self._watcher_timer = loop.call_later(WATCHER_NOTE_EVERY_S, self._flush_watchers)

    def _flush_watchers(self) -> None:
        self._watcher_timer = None
        joined, left = self._watchers_joined, self._watchers_left
        self._watchers_joined = self._watchers_left = 0
        if joined or left:
            n = len(self.presence.view.watchers)
            self.c.note(
                f"participant view: watchers {joined} connected, {left} disconnected ({n} watching)"
            )

    # ------------------------------------------------------------------ page server
    def socket_connect(self, cid: int, token_role: str) -> str:
        was = self.presence.socket.participant
        role = self.presence.socket_connect(cid, claim=token_role == "participant")
        if role == "participant" and was is not None and was != cid:  # displaced: told so
            self.spawn(self.side.send(was, {"type": "role", "role": "watcher"}))
            self.c.note(f"wrapper page: socket {was} only watches now (a newer page with the link)")
        self.spawn(self.side.send(cid, {"type": "device", "device": self.c.state.device}))
        self.spawn(self.side.send(cid, self.participant.page_state()))
        self.sockets[cid] = {"role": role, "t": time.perf_counter()}
        self.c.note(f"wrapper page: socket {cid} connected as {role}")
        return role

    def socket_disconnect(self, cid: int) -> None:
        info = self.sockets.pop(cid, {})
        self.presence.socket_disconnect(cid)
        self.c.note(f"wrapper page: socket {cid} ({info.get('role', '?')}) disconnected")

    def socket_message(self, cid: int, msg: dict, t_rx: float) -> None:
        info = self.sockets.setdefault(cid, {"role": "?"})
        kind = msg["type"]
        info["t"] = t_rx
        if kind == "visibility":
            self.presence.visibility(cid, msg["hidden"])
            info["hidden"] = msg["hidden"]
            return
        if kind == "hello":
            info["page"] = str(msg.get("page", ""))[:32]
            return
        if kind == "ping":
            self.spawn(self.side.send(cid, {"type": "pong", "t": msg.get("t")}))
            return
        if kind == "display":
            s = self.c.session
            if self.presence.is_participant_socket(cid) and s is not None and s.person:
                s.display_report(
                    msg.get("samples", []), msg.get("fps"), str(msg.get("renderer", ""))[:200],
                    msg.get("rtt_ms"),
                )  # fmt: skip
            return
        if kind == "ready":
            if self.presence.is_participant_socket(cid):
                self.c.page_ready()
            return
        if kind == "answer":
            if self.presence.is_participant_socket(cid):
                self.c.page_answer(msg.get("step"), msg.get("item"), msg.get("value"))
            elif ("answer", cid) not in self._ignored:
                self._ignored.add(("answer", cid))
                self.c.note(f"questionnaire answer from watcher socket {cid} ignored")
            return
        event = steering_of(msg, t_rx)  # gamepad, keys or slider: the one input event
        value, device, seq = event.value, event.device, event.seq
        if kind == "gamepad":  # the console's device test shows the pad
            info.update(pad=str(msg.get("id", ""))[:40], axes=msg.get("axes", []))
            info["buttons"] = msg.get("buttons")
        else:
            info["slider" if kind == "slider" else "keys"] = msg.get("value")
        if self.presence.is_participant_socket(cid):
            s = self.c.session
            if s is not None and s.person:
                s.steer(event)
                if seq >= 0 and seq not in self.arrivals:  # the bench's stage budget
                    self.arrivals[seq] = t_rx
                    if len(self.arrivals) > 4096:
                        for old in list(self.arrivals)[:2048]:
                            del self.arrivals[old]
            self._other_device(cid, device, value, t_rx)
        elif ("socket", cid) not in self._ignored:
            self._ignored.add(("socket", cid))
            self.c.note(f"{device} input from watcher socket {cid} ignored")

    def _other_device(self, cid: int, device: str, value: object, t_rx: float) -> None:
        """A key pressed (or a stick pushed) while the session steers with another device:
        a hint on the page and an event in the log, at most every :data:`HINT_EVERY_S`."""
        want = self.c.state.device
        if device == want or want not in PERSON_DEVICES:
            return
        if not isinstance(value, int | float) or isinstance(value, bool) or abs(value) < 0.5:
            return  # a released key, a stick at rest or a pad's drift
        if t_rx - self._hinted.get(cid, -math.inf) < HINT_EVERY_S:
            return
        self._hinted[cid] = t_rx
        text = wrong_device_hint(want)
        self.spawn(self.side.send(cid, {"type": "hint", "text": text}))
        used = {"keyboard": "an arrow key", "gamepad": "the gamepad"}.get(device, device)
        self.c.note(
            f"the participant used {used}, not the session's {want}: hint shown", level="warning"
        )

    def socket_flood(self, cid: int, dropped: int, received: int) -> None:
        role = "participant" if self.presence.is_participant_socket(cid) else "watcher"
        self.c.note(
            f"wrapper page: socket {cid} ({role}) sent {received} messages in a second:"
            f" {dropped} dropped unread (the latest kept)",
            level="warning",
        )

    def viser_flood(self, role: str, dropped: int, received: int) -> None:
        self.c.note(
            f"viser socket ({role}) sent {received} messages in a second: {dropped} dropped unread",
            level="warning",
        )

    def viser_slow(self, role: str) -> None:
        self.c.note(
            f"viser socket ({role}) closed: it did not take the scene's updates in time"
            " (a frozen tab or a page that does not read); it may reconnect",
            level="warning",
        )

    def socket_malformed(self, cid: int, why: str) -> None:
        self.c.note(f"wrapper page: socket {cid} closed: malformed message: {why}", level="warning")
