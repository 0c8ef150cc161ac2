"""A flood of websocket messages does not starve the participant's input (loopback only).

A real page server; the participant's page sends a gamepad value every 20 ms (its send time
in the message), while four watcher sockets from another process send as fast as they can
for two seconds, and then the participant's own socket floods. Bounded: a few seconds,
127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
import websockets

from hitl_app.gui.guard import Guard
from hitl_app.gui.page_server import BURST, RATE_PER_S, WATCHER_CLOSE_PER_S, PageServer
from hitl_app.session.steering import GAMEPAD_STALE_S

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

FLOODER = textwrap.dedent(
    """
    import asyncio, sys, time, websockets
    port, token, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    async def one():
        url, origin = f"ws://127.0.0.1:{port}/{token}/ws", f"http://127.0.0.1:{port}"
        n = 0
        try:
            async with websockets.connect(url, origin=origin) as ws:
                end = time.monotonic() + seconds
                msg = '{"type": "gamepad", "axes": [-0.9], "id": "flood"}'
                while time.monotonic() < end:
                    await ws.send(msg)
                    n += 1
                    if n % 64 == 0:
                        await asyncio.sleep(0)
        except websockets.exceptions.ConnectionClosed:
            pass
        return n
    async def main():
        print(sum(await asyncio.gather(*(one() for _ in range(4)))))
    asyncio.run(main())
    """
)


def test_the_participant_stays_fresh_under_a_flood():
    got: list[tuple[float, float, float]] = []  # (t delivered, t sent, value)
    floods: list[tuple[int, int, int]] = []
    participant: list[int] = []
    ready = threading.Event()
    box: dict = {}

    def serve():
        async def main():
            side: PageServer

            def connect(cid, role):
                if not participant:
                    participant.append(cid)
                return "participant" if cid == participant[0] else "watcher"

            def message(cid, msg, t_rx):
                if participant and cid == participant[0] and msg["type"] == "gamepad":
                    got.append((time.perf_counter(), float(msg["id"]), msg["axes"][0]))

            guard = Guard(
                "page server",
                bind="127.0.0.1",
                tokens={"tok": "participant"},
                port=lambda: side.port,
                cookie=True,
            )
            side = PageServer(
                viser_port=lambda: 1,
                guard=guard,
                on_connect=connect,
                on_disconnect=lambda cid: None,
                on_message=message,
                on_malformed=lambda cid, why: None,
                listens=lambda cid: bool(participant) and cid == participant[0],
                on_flood=lambda *a: floods.append(a),
            )
            box["port"] = await side.start("127.0.0.1", 0)
            box["side"] = side
            box["stop"] = asyncio.Event()
            box["loop"] = asyncio.get_running_loop()
            ready.set()
            await box["stop"].wait()
            await side.stop()

        asyncio.run(main())

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    assert ready.wait(10)
    port = box["port"]
    sent: list[float] = []
    flood_sent: list[float] = []

    async def page():
        url, origin = f"ws://127.0.0.1:{port}/tok/ws", f"http://127.0.0.1:{port}"
        async with websockets.connect(url, origin=origin) as ws:
            t_end = time.perf_counter() + 3.0
            k = 0
            while time.perf_counter() < t_end:  # 50 Hz, as the page polls
                t = time.perf_counter()
                await ws.send(json.dumps({"type": "gamepad", "axes": [k / 1e4], "id": repr(t)}))
                sent.append(t)
                k += 1
                await asyncio.sleep(max(0.0, 0.02 - (time.perf_counter() - t)))
            # then the participant's own socket floods for a second: the latest is kept
            t_end = time.perf_counter() + 1.0
            while time.perf_counter() < t_end:
                t = time.perf_counter()
                await ws.send(json.dumps({"type": "gamepad", "axes": [0.5], "id": repr(t)}))
                flood_sent.append(t)
                if len(flood_sent) % 32 == 0:
                    await asyncio.sleep(0)
            await ws.send(json.dumps({"type": "gamepad", "axes": [0.25], "id": repr(t)}))
            await asyncio.sleep(0.3)

    flooder = None

    def start_flood():
        nonlocal flooder
        flooder = subprocess.Popen(
            [sys.executable, "-c", FLOODER, str(port), "tok", "2.0"],
            stdout=subprocess.PIPE,
            text=True,
        )

    threading.Timer(0.3, start_flood).start()
    try:
        asyncio.run(page())
    finally:
        if flooder is not None:
            flooded = int(flooder.communicate(timeout=20)[0].strip() or 0)
        box["loop"].call_soon_threadsafe(box["stop"].set)
        th.join(10)
    side = box["side"]
    steady = [(d, s, v) for d, s, v in got if v != 0.5 and v != 0.25]
    delays = np.array([d - s for d, s, _ in steady])
    print(
        f"\nflood: {flooded} messages from 4 watcher sockets; participant: {len(steady)} of"
        f" {len(sent)} delivered, delay p50 {np.median(delays) * 1e3:.1f} ms,"
        f" p99 {np.percentile(delays, 99) * 1e3:.1f} ms, max {delays.max() * 1e3:.1f} ms;"
        f" own flood {len(flood_sent)} sent, {sum(v == 0.5 for _, _, v in got)} read"
    )
    # it was a flood, until each watcher was cut off for sending too much
    assert flooded > 4 * WATCHER_CLOSE_PER_S
    assert len(steady) == len(sent)  # every one of the participant's 50 Hz values
    # fresh: never as old as a gamepad value that counts as stale (then neutral)
    assert np.median(delays) < 0.02 and delays.max() < GAMEPAD_STALE_S
    own = sum(v == 0.5 for _, _, v in got)
    assert len(flood_sent) > 3 * RATE_PER_S  # the participant's socket flooded too
    assert own <= RATE_PER_S * 1.5 + BURST  # parsed at the rate limit, not all of them
    assert got[-1][2] == 0.25  # the latest value is the one kept
    assert side.flood_drops >= 4 * WATCHER_CLOSE_PER_S and floods  # and it was reported
