"""Who is the participant, and is the participant there: roles and presence of the browsers.

Two kinds of connection come from the participant's page: the viser client (the view and the
slider) and, through the wrapper page, the page server's websocket (gamepad, arrow keys and
the tab's visibility). The participant's role goes with the participant's token (the link
serve printed, :mod:`hitl_app.gui.guard`), not with who came first: a connection that bears
it is the participant's, the newest one if there are several (a reload before the old socket
closed, a second tab: the older one only watches from then on); every other connection (the
view-only link) only watches and its input is ignored. When the participant's connection
closes, the newest other open one with the token takes the role back; if there is none the
role is vacant until a connection with the token arrives: nobody else takes it.

The participant is *away* when any of these holds (the reasons, in the log):

- ``"page closed"``: no participant viser client;
- ``"tab hidden"``: the wrapper page reported ``visibilitychange`` to hidden;
- ``"controller page closed"``: the active device comes over the websocket (gamepad,
  keyboard) and the participant's websocket is gone.

:class:`Presence` is plain state, called on the asyncio loop only; it reports each change of
the reasons (and so of the away state) to ``on_change(away, reasons)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["Presence"]


@dataclass
class _Role:
    participant: int | None = None
    watchers: set[int] = field(default_factory=set)
    claimants: list[int] = field(default_factory=list)  # open, with the token, oldest first

    def connect(self, cid: int, *, claim: bool) -> str:
        """``claim``: the connection bears the participant's token."""
        if claim:
            if self.participant is not None:
                self.watchers.add(self.participant)
            self.participant = cid
            self.claimants.append(cid)
            return "participant"
        self.watchers.add(cid)
        return "watcher"

    def disconnect(self, cid: int) -> str | None:
        if cid in self.claimants:
            self.claimants.remove(cid)
        if cid == self.participant:
            self.participant = None
            if self.claimants:  # the newest other page with the link takes the role back
                self.participant = self.claimants[-1]
                self.watchers.discard(self.participant)
            return "participant"
        if cid in self.watchers:
            self.watchers.discard(cid)
            return "watcher"
        return None


class Presence:
    """Roles of the participant's browsers and the away state (see the module docstring).

    Parameters
    ----------
    on_change : callable (away: bool, reasons: list of str) -> None, optional
        Called when the away state flips.
    needs_websocket : bool, optional
        Whether the active device comes over the websocket (gamepad, keyboard).
    """

    def __init__(
        self,
        on_change: Callable[[bool, list[str]], None] | None = None,
        *,
        needs_websocket: bool = False,
    ) -> None:
        self.on_change = on_change
        self.view = _Role()
        self.socket = _Role()
        self.hidden = False
        self.needs_websocket = needs_websocket
        self._reasons = tuple(self.reasons())

    # ------------------------------------------------------------------ state
    def reasons(self) -> list[str]:
        """Why the participant counts as away (empty when present)."""
        out = []
        if self.view.participant is None:
            out.append("page closed")
        if self.hidden:
            out.append("tab hidden")
        if self.needs_websocket and self.socket.participant is None:
            out.append("controller page closed")
        return out

    @property
    def away(self) -> bool:
        return bool(self.reasons())

    def is_participant_view(self, cid: int | None) -> bool:
        """Whether viser client ``cid`` is the participant's."""
        return cid is not None and cid == self.view.participant

    def is_participant_socket(self, cid: int) -> bool:
        return cid == self.socket.participant

    def _check(self) -> None:
        reasons = tuple(self.reasons())
        if reasons != self._reasons:
            self._reasons = reasons
            if self.on_change is not None:
                self.on_change(bool(reasons), list(reasons))

    # ------------------------------------------------------------------ events
    def set_needs_websocket(self, needs: bool) -> None:
        self.needs_websocket = needs
        self._check()

    def view_connect(self, cid: int, *, claim: bool) -> str:
        """A viser client connected, with the participant's token (``claim``) or not;
        returns its role (``participant`` or ``watcher``)."""
        role = self.view.connect(cid, claim=claim)
        self._check()
        return role

    def view_disconnect(self, cid: int) -> str | None:
        role = self.view.disconnect(cid)
        self._check()
        return role

    def socket_connect(self, cid: int, *, claim: bool) -> str:
        role = self.socket.connect(cid, claim=claim)
        if role == "participant":
            self.hidden = False
        self._check()
        return role

    def socket_disconnect(self, cid: int) -> str | None:
        role = self.socket.disconnect(cid)
        if role == "participant":
            self.hidden = False  # a closed page is "closed", not "hidden"
        self._check()
        return role

    def visibility(self, cid: int, hidden: bool) -> None:
        """The wrapper page ``cid`` reported its visibility (ignored from watchers)."""
        if cid == self.socket.participant:
            self.hidden = bool(hidden)
            self._check()

    def describe(self) -> dict:
        """Plain summary for the console."""
        return {
            "view_participant": self.view.participant,
            "view_watchers": sorted(self.view.watchers),
            "socket_participant": self.socket.participant,
            "socket_watchers": sorted(self.socket.watchers),
            "hidden": self.hidden,
            "away": self.away,
            "reasons": self.reasons(),
        }
