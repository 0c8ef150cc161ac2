"""A bounded send queue per websocket: one slow page never holds up another.

Awaiting each socket's ``send`` in turn lets a page that does not read (a frozen tab, a
watcher on a slow link) delay every page after it until its ping times out (about 10 s
measured). Here each socket gets a :class:`SendQueue` of at most :data:`MAX_QUEUED`
messages and a task of its own that sends them; putting a message never waits. When a
queue is full, what goes is, in this order: the oldest *replaceable* message that a newer one
of its kind already replaces (a readout, the page's screen, the session's device: each
carries its whole value), the oldest readout (the next tick's carries the whole value again),
the oldest message of all. The drops are counted. A device or a screen without a newer copy
waiting is never dropped while anything else can go: once dropped, nothing sends it again
(the page kept the last session's device, and its controls, for the whole session).
"""

from __future__ import annotations

import asyncio
import collections
import json
from collections.abc import Awaitable, Callable

__all__ = ["MAX_QUEUED", "REPLACEABLE", "SendQueue"]

#: Messages waiting for one socket at most (at 25 readouts a second: 0.6 s of them).
MAX_QUEUED = 16
#: Message types whose next message replaces the last (each carries a whole state).
REPLACEABLE = frozenset({"dev", "page", "device"})
#: Of those, the ones that come again by themselves, each tick: the readout.
STREAMED = frozenset({"dev"})


class SendQueue:
    """The messages waiting for one socket, sent in order by one task.

    Parameters
    ----------
    send : callable (text) -> awaitable
        The socket's send; an exception from it (the socket closed) ends the queue.
    maxlen : int, optional
        At most this many messages wait (:data:`MAX_QUEUED`).
    """

    def __init__(self, send: Callable[[str], Awaitable[None]], *, maxlen: int = MAX_QUEUED):
        self._send = send
        self.maxlen = maxlen
        self._items: collections.deque[tuple[str, str]] = collections.deque()
        self._ready = asyncio.Event()
        self.dropped = 0
        self.sent = 0
        self.closed = False
        self._task = asyncio.ensure_future(self._run())

    def __len__(self) -> int:
        return len(self._items)

    def put(self, message: dict) -> None:
        """Queue ``message`` (never waits); a full queue drops its oldest replaceable one."""
        if self.closed:
            return
        if len(self._items) >= self.maxlen:
            self._drop_one()
        self._items.append((str(message.get("type", "")), json.dumps(message)))
        self._ready.set()

    def _drop_one(self) -> None:
        later: set[str] = set()  # the kinds seen after each item, walking from the newest
        superseded = streamed = None
        for i in range(len(self._items) - 1, -1, -1):
            kind = self._items[i][0]
            if kind in REPLACEABLE and kind in later:
                superseded = i
            if kind in STREAMED:
                streamed = i
            later.add(kind)
        i = superseded if superseded is not None else streamed if streamed is not None else 0
        del self._items[i]
        self.dropped += 1

    async def _run(self) -> None:
        try:
            while not self.closed:
                if not self._items:
                    self._ready.clear()
                    await self._ready.wait()
                    continue
                _, text = self._items.popleft()
                await self._send(text)
                self.sent += 1
        except asyncio.CancelledError:
            raise
        except Exception:  # the socket closed: nothing more goes to it
            self.closed = True
            self._items.clear()

    def close(self) -> None:
        """Stop sending (the socket is gone); what waits is dropped."""
        self.closed = True
        self._items.clear()
        self._task.cancel()
