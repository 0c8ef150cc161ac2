"""Only serve's own pages with their token reach the console, the view and the page server.

A real :class:`ServeApp` (in-process, free ports on 127.0.0.1) and raw websocket and HTTP
clients that send what an attacker's page or script would: a foreign ``Origin``, no token,
a DNS-rebinding ``Host``. The browser version (a real cross-origin page in Chromium) is in
``test_browser_serve.py``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import socket
import time

import pytest
import viser
import websockets
from websockets.datastructures import Headers
from websockets.http11 import Request

from hitl_app.gui.guard import Guard, allowed_hosts, is_local
from hitl_app.serve.app import ServeApp, ServeOptions, exposure_warnings

PROTO = [f"viser-v{viser.__version__}"]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    opts = ServeOptions(
        port=0,
        console_port=0,
        page_port=0,
        sessions_dir=tmp_path_factory.mktemp("sessions"),
        autostart=False,
        in_process=True,
    )
    a = ServeApp(opts)
    th = a.run_in_thread()
    yield a
    a.stop_threadsafe("tests done")
    th.join(15)


def _servers(app):
    """(name, port, a token that is valid there, websocket path) of each server."""
    t = app.tokens
    return [
        ("console", app.console.server.get_port(), t["console"], f"/{t['console']}"),
        ("view", app.participant.server.get_port(), t["participant"], f"/{t['participant']}"),
        ("side", app.side.port, t["participant"], f"/{t['participant']}/ws"),
    ]


async def _try(url, origin, *, sock=None, headers=None) -> int:
    """101 if the socket opened (and the server said something or kept quiet), else the
    HTTP status of the refusal."""
    try:
        async with websockets.connect(
            url, origin=origin, subprotocols=PROTO, sock=sock, additional_headers=headers
        ) as ws:
            try:
                await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                pass
            return 101
    except websockets.exceptions.InvalidStatus as err:
        return err.response.status_code


@pytest.mark.parametrize("server", ["console", "view", "side"])
def test_foreign_origin_missing_token_and_rebinding_are_refused(app, server):
    name, port, token, path = next(s for s in _servers(app) if s[0] == server)
    here = f"127.0.0.1:{port}"
    own = f"http://{here}"

    async def main():
        out = {
            "foreign origin": await _try(f"ws://{here}{path}", "http://evil.example"),
            "no origin": await _try(f"ws://{here}{path}", None),
            "sibling port origin": await _try(f"ws://{here}{path}", "http://127.0.0.1:1"),
            "no token": await _try(f"ws://{here}/ws" if name == "side" else f"ws://{here}/", own),
            "wrong token": await _try(f"ws://{here}{path.replace(token, 'x' * len(token))}", own),
        }
        # DNS rebinding: the browser resolved evil.example to 127.0.0.1, so Host and Origin
        # both say evil.example (and agree with each other)
        sock = socket.create_connection(("127.0.0.1", port))
        out["rebinding"] = await _try(
            f"ws://evil.example:{port}{path}", f"http://evil.example:{port}", sock=sock
        )
        out["own page"] = await _try(f"ws://{here}{path}", own)
        out["localhost name"] = await _try(
            f"ws://localhost:{port}{path}", f"http://localhost:{port}"
        )
        return out

    out = asyncio.run(main())
    assert out == {
        "foreign origin": 403,
        "no origin": 403,
        "sibling port origin": 403,
        "no token": 403,
        "wrong token": 403,
        "rebinding": 403,
        "own page": 101,
        "localhost name": 101,
    }


def test_pages_need_their_token_and_the_token_roles_are_distinct(app):
    import urllib.error
    import urllib.request

    def get(url):
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as err:
            return err.code, err.read()

    t = app.tokens
    cport = app.console.server.get_port()
    assert get(f"http://127.0.0.1:{cport}/")[0] == 403
    status, body = get(app.urls["console"])
    assert status == 200 and b"<html" in body[:200].lower()
    assert t["console"] in app.urls["console"] and t["participant"] in app.urls["participant"]
    assert t["view"] in app.urls["view"]
    assert len({t["console"], t["participant"], t["view"]}) == 3
    # the participant's token does not open the console
    status, _ = get(f"http://127.0.0.1:{cport}/{t['participant']}/")
    assert status == 403
    assert app.guards["console"].refused >= 1


def _request(path, **headers) -> Request:
    return Request(path, Headers(list(headers.items())))


def test_guard_rules():
    g = Guard("x", bind="127.0.0.1", tokens={"abc": "console"}, port=lambda: 81)
    up = {"Upgrade": "websocket"}
    assert g.check(_request("/abc", Host="localhost:81", Origin="http://localhost:81", **up)).ok
    assert g.check(_request("/abc/", Host="127.0.0.1:81")).rest == "/"
    refused = [
        _request("/abc", Host="localhost:82", Origin="http://localhost:82", **up),  # other port
        _request("/abc", Host="LOCALHOST:81", Origin="http://evil:81", **up),
        _request("/abc", Host="10.0.0.5:81", Origin="http://10.0.0.5:81", **up),  # not bound
        _request("/abd", Host="localhost:81", Origin="http://localhost:81", **up),
        _request("/", Host="localhost:81"),
        _request("/abc", Host="localhost"),  # no port
    ]
    assert [g.check(r).ok for r in refused] == [False] * len(refused)
    wild = allowed_hosts("0.0.0.0")
    assert wild("192.168.1.20") and wild("[fe80::1]") and wild("localhost")
    assert not wild("evil.example")
    lan = allowed_hosts("192.168.1.20")
    assert lan("192.168.1.20") and not lan("localhost") and not lan("10.0.0.1")
    assert is_local("127.0.0.1") and is_local("::1") and not is_local("0.0.0.0")


def test_serve_warns_when_it_binds_beyond_localhost():
    assert exposure_warnings(ServeOptions()) == []
    lan = exposure_warnings(ServeOptions(host="0.0.0.0"))
    assert len(lan) == 1 and "participant" in lan[0] and "beyond this machine" in lan[0]
    both = exposure_warnings(ServeOptions(host="192.168.1.20", console_host="0.0.0.0"))
    assert len(both) == 2 and "console" in both[1]


# --------------------------------------------------------------------------- hostile values
def _gui_update(uuid: str, value) -> bytes:
    import msgspec

    return msgspec.msgpack.encode(
        {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
    )


def _camera() -> bytes:
    """What a browser sends first (viser counts a client as connected from then on)."""
    import msgspec

    return msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage",
            "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [0.0, 0.0, 5.0],
            "fov": 1.0,
            "near": 0.01,
            "far": 100.0,
            "image_height": 600,
            "image_width": 800,
            "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0],
        }
    )


@pytest.mark.parametrize("field", ["trial", "trials", "duration"])
def test_a_huge_number_from_a_browser_locks_nobody_out(app, field):
    """What typing 100000000000000000000 into "of N" sends (a JS number: a float64)."""
    from hitl_app.gui.experimenter import MAX_DURATION_S, MAX_TRIALS

    c = app.console
    handle = getattr(c, field)
    port = c.server.get_port()
    url, own = f"ws://127.0.0.1:{port}/{app.tokens['console']}", f"http://127.0.0.1:{port}"

    async def backlog(ws) -> bytes:  # viser's frames: a 16-byte header, then zstd
        import zstandard

        got = b""
        while b"ReplayDoneMessage" not in got:
            frame = await asyncio.wait_for(ws.recv(), 5)
            got += zstandard.ZstdDecompressor().decompress(frame[16:], max_output_size=1 << 26)
        return got

    async def main():
        async with websockets.connect(url, origin=own, subprotocols=PROTO) as ws:
            await backlog(ws)
            await ws.send(_camera())
            await asyncio.sleep(0.3)
            await ws.send(_gui_update(handle._impl.uuid, 1e20))
            await asyncio.sleep(0.5)
        # every console (a new one, and the one that sent it, reloaded) still gets the form
        async with websockets.connect(url, origin=own, subprotocols=PROTO) as ws:
            return await backlog(ws)

    assert b"ReplayDoneMessage" in asyncio.run(main())
    st = c.settings()
    assert st.trial <= MAX_TRIALS and st.trials <= MAX_TRIALS
    assert st.duration_s is None or st.duration_s <= MAX_DURATION_S
    deadline = time.monotonic() + 5
    top = MAX_DURATION_S if field == "duration" else MAX_TRIALS
    while handle.value != top and time.monotonic() < deadline:
        time.sleep(0.05)
    assert handle.value == top  # clamped to the field's maximum, shown to everyone
    handle.value = 1.0 if field != "duration" else 120.0


def test_an_empty_participant_id_is_refused_not_replaced(app):
    field = app.console.participant
    before = field.value
    field.value = "   "
    try:
        st = app.console.settings()
    finally:
        field.value = before
    assert st.participant == ""  # not silently "P00"
    app.call(lambda: app.start(st))
    time.sleep(0.3)
    assert app.session is None and not app.busy


def test_two_serves_on_one_sessions_folder_warn(tmp_path):
    first = ServeApp(ServeOptions(sessions_dir=tmp_path, port=0, console_port=0, page_port=0))
    second = ServeApp(ServeOptions(sessions_dir=tmp_path, port=0, console_port=0, page_port=0))
    assert first.shared_folder is None
    assert second.shared_folder and "another hitl-app serve" in second.shared_folder
    assert str(os.getpid()) in second.shared_folder
    assert any("another hitl-app serve" in n for n in second.conductor.state.notes)
    first._folder_lock.close()  # the first one ends: the next one is alone
    third = ServeApp(ServeOptions(sessions_dir=tmp_path, port=0, console_port=0, page_port=0))
    assert third.shared_folder is None


def test_a_flooding_viser_socket_is_rate_limited_then_closed(app):
    """Messages beyond the rate are dropped before viser parses them; a socket sending more
    than VISER_CLOSE_PER_S in a second is closed; the flood is a note (a session event)."""
    from hitl_app.gui.guard import VISER_BURST, VISER_RATE_PER_S

    c = app.console
    handled: dict[int, int] = {}

    def attach(client):
        handled.setdefault(client.client_id, 0)

        def count(_cam):
            handled[client.client_id] += 1

        client.camera.on_update(count)

    c.server.on_client_connect(attach)
    port = c.server.get_port()
    url, own = f"ws://127.0.0.1:{port}/{app.tokens['console']}", f"http://127.0.0.1:{port}"
    msg = _camera()

    async def main():
        async with websockets.connect(url, origin=own, subprotocols=PROTO) as ws:
            await ws.send(msg)  # connected from the first camera message on
            await asyncio.sleep(0.4)
            # this socket's messages only: another page of an earlier test may still be
            # connected and moving its camera
            mine = max(handled)
            before = handled[mine]
            t0 = time.perf_counter()
            for _ in range(600):  # a burst well beyond the bucket, in a fraction of a second
                await ws.send(msg)
            burst_s = time.perf_counter() - t0
            await asyncio.sleep(0.6)
            got = handled[mine] - before
            closed = None
            try:  # then more than VISER_CLOSE_PER_S in a second: the server closes it
                end = time.monotonic() + 3.0
                while time.monotonic() < end:
                    await ws.send(msg)
            except websockets.exceptions.ConnectionClosed as err:
                closed = err.rcvd.code if err.rcvd else None
            return got, burst_s, closed

    got, burst_s, closed = asyncio.run(main())
    assert got <= VISER_BURST + VISER_RATE_PER_S * (burst_s + 0.1) + 5, (got, burst_s)
    assert got >= VISER_BURST // 2  # the bucket's burst did get through
    assert closed == 1008
    notes = app.conductor.state.notes
    assert any("viser socket (console) sent" in n and "dropped unread" in n for n in notes)


def test_console_text_fields_refuse_a_value_too_long(app):
    """An id or a path longer than its bound is not taken: one line says which and why."""
    from hitl_app.study.fields import MAX_ID_CHARS, MAX_PATH_CHARS
    from hitl_app.study.runner import StudyRequest, StudyRunner

    c = app.console
    port = c.server.get_port()
    url, own = f"ws://127.0.0.1:{port}/{app.tokens['console']}", f"http://127.0.0.1:{port}"
    before_id, before_file = c.participant.value, c.study_file.value

    async def main():
        async with websockets.connect(url, origin=own, subprotocols=PROTO) as ws:
            await ws.send(_camera())
            await asyncio.sleep(0.3)
            await ws.send(_gui_update(c.participant._impl.uuid, "P" * 5000))
            await ws.send(_gui_update(c.study_file._impl.uuid, "/x" * MAX_PATH_CHARS))
            await asyncio.sleep(0.6)

    asyncio.run(main())
    assert c.participant.value == before_id and c.study_file.value == before_file
    said = f"Participant id: at most {MAX_ID_CHARS} characters, got 5,000: not taken."
    assert c.state.content == said
    assert c.study_state.content.startswith(f"Study file: at most {MAX_PATH_CHARS} characters")
    # the same bounds where the values are used (a value read before the field's check)
    st = c.settings()
    long = dataclasses.replace(st, participant="P" * (MAX_ID_CHARS + 1))
    assert long.too_long() == f"Participant id: at most {MAX_ID_CHARS} characters, got 65"
    app.call(lambda: app.start(long))
    time.sleep(0.3)
    assert app.session is None and c.state.content.startswith("Cannot start: Participant id")
    with pytest.raises(Exception, match="Participant id: at most 64 characters") as err:
        StudyRunner.assign(StudyRequest("quick-study", "Q" * 70), app.sessions_dir)
    assert "\n" not in str(err.value)


def test_a_cancelled_viser_send_is_cancelled_even_when_the_send_has_just_finished():
    """viser's handler cancels a client's producers when its frame is malformed and waits for
    them; a send whose cancel was lost (Python 3.11's wait_for returns the finished inner
    send instead) left the producer parked for the next scene update: the malformed-frame
    socket closed seconds later, or never on a quiet server."""
    from types import SimpleNamespace

    from hitl_app.gui.guard import _bounded_send

    async def main():
        lost = 0
        for yields in range(4):  # the cancel lands at each step of a short send

            async def inner(message, n=yields):
                for _ in range(n):
                    await asyncio.sleep(0)

            conn = SimpleNamespace(send=inner, transport=None)
            send = _bounded_send(conn, "participant", None)
            task = asyncio.create_task(send(b"x"))
            for _ in range(yields + 1):
                await asyncio.sleep(0)
            asked = task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
            lost += asked and not task.cancelled()
        return lost

    assert asyncio.run(main()) == 0
