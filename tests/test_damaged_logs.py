"""One flipped byte costs one chunk, not the rest of the log.

A real 20 s session log (headless), damaged the ways a disk or a copy damages files: a byte
flipped inside a chunk's data (the CRC catches it), inside a chunk's length (the record
boundary is broken), with the summary present and without it (a crashed file). Every reader
(read_session, its filtered read, replay, recover) skips the damaged chunk, says which ticks are
missing and reads the rest.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.log.reader import read_session
from hitl_app.log.recover import recover_session
from hitl_app.session.logged_run import log_run
from hitl_app.session.replay import replay_session

SECONDS = 20


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> Path:
    cfg = apply_overrides(load_preset("paper"), [f"scenario.duration_s={SECONDS}"])
    _, path = log_run(cfg, "adaptive", tmp_path_factory.mktemp("logs"), study="t")
    return path


def chunks(blob: bytes) -> list[tuple[int, int]]:
    """(offset, record length) of every chunk record, by a walk of the data section."""
    out, pos = [], 8
    while pos + 9 <= len(blob):
        op, n = struct.unpack_from("<BQ", blob, pos)
        if op == 0x0F:
            return out
        if op == 0x06:
            out.append((pos, 9 + n))
        pos += 9 + n
    return out


def data_end(blob: bytes) -> int:
    pos = 8
    while True:
        op, n = struct.unpack_from("<BQ", blob, pos)
        if op == 0x0F:
            return pos
        pos += 9 + n


def damaged(tmp: Path, intact: Path, *, where: str, summary: bool, index: int = 5) -> Path:
    blob = bytearray(intact.read_bytes())
    offset, length = chunks(bytes(blob))[index]
    end = data_end(bytes(blob))
    if where == "data":
        blob[offset + length - length // 3] ^= 0x5A
    elif where == "length":  # the chunk's record length 16 bytes off: the walk misaligned
        blob[offset + 1] ^= 0x10
    elif where == "length-high":  # a high byte of the length: past the end of the file
        blob[offset + 6] ^= 0x01
    else:  # the opcode: no record kind, the walk has to find the next record
        blob[offset] ^= 0x50
    if not summary:
        blob = blob[:end]  # as a crash leaves it: no summary
    out = tmp / f"{where}-{'summary' if summary else 'nosummary'}-{intact.name}"
    out.write_bytes(bytes(blob))
    return out


@pytest.mark.parametrize("summary", [True, False], ids=["finished", "crashed"])
@pytest.mark.parametrize("where", ["data", "length", "length-high", "opcode"])
def test_a_flipped_byte_loses_one_chunk_and_the_rest_is_read(tmp_path, intact, where, summary):
    whole = read_session(intact)
    n = whole.ticks
    path = damaged(tmp_path, intact, where=where, summary=summary)
    data = read_session(path)
    assert data.damaged and len(data.damage) == 1
    assert data.end is not None or not summary  # the end record is found
    if summary:
        assert not data.crashed and data.end["reason"] == whole.end["reason"]
    missing = data.missing_ticks
    if where.startswith("length"):  # the chunk's own fields give its length: nothing lost
        assert missing == [] and "repaired" in data.damage[0].reason
        assert data.messages == whole.messages or not summary
        assert data.messages["/plant/state"] == whole.messages["/plant/state"]
        return
    assert len(missing) == 1
    first, last = missing[0]
    assert 0 < first <= last < n - 1 and last - first < 40  # one chunk's ticks
    assert data.ticks == n - (last - first + 1)
    assert f"{first}-{last}" in data.describe_damage()
    # every tick outside the gap is read, and equal to the intact log's
    got = {m["tick"]: m for m in data.messages["/plant/state"]}
    want = {m["tick"]: m for m in whole.messages["/plant/state"]}
    assert set(want) - set(got) == set(range(first, last + 1))
    assert all(got[k] == want[k] for k in got)
    # the fast scanner agrees
    scan = read_session(path, topics=["/plant/state"])
    assert [m["tick"] for m in scan.messages["/plant/state"]] == sorted(got)
    assert scan.missing_ticks == missing and scan.damaged


def test_replay_goes_on_after_the_gap_and_says_so(tmp_path, intact):
    whole = replay_session(intact)
    path = damaged(tmp_path, intact, where="data", summary=True)
    r = replay_session(path)
    ((first, last),) = r.missing
    assert not r.crashed and r.ticks == whole.ticks - (last - first + 1)
    assert r.tick[-1] == whole.ticks - 1  # read to the end, not to the gap
    before = r.tick < first
    np.testing.assert_array_equal(r.K_h_hat[before], whole.K_h_hat[:first])  # exact there
    assert r.max_abs_diff == 0.0  # over the ticks before the gap
    s = r.summary()
    assert s["missing_ticks"] == [[first, last]] and s["damaged"]


def test_recover_copies_every_readable_message_of_a_damaged_log(tmp_path, intact):
    path = damaged(tmp_path, intact, where="opcode", summary=False)
    blob = path.read_bytes()
    before = read_session(path)
    out = recover_session(path)
    assert out != path and path.read_bytes() == blob  # the original stays as it was
    copy = read_session(out)
    assert not copy.damaged and not copy.truncated and copy.recovered
    assert copy.ticks == before.ticks
    assert copy.end["missing_ticks"] == before.describe_damage().split("ticks missing: ")[1]
    # a finished log with a damaged chunk is recovered too (the copy is clean)
    out2 = recover_session(damaged(tmp_path, intact, where="data", summary=True))
    assert read_session(out2).ticks == before.ticks and not read_session(out2).damaged
