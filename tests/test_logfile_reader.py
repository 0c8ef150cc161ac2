"""The fast chunk reader gives exactly what mcap's own reader gives."""

import json

from mcap.reader import make_reader

from hitl_app.config import apply_overrides, load_preset
from hitl_app.log.reader import read_session
from hitl_app.session.logged_run import log_run


def test_fast_reader_matches_the_standard_reader(tmp_path):
    cfg = apply_overrides(load_preset("paper"), ["scenario.duration_s=8"])
    _, path = log_run(cfg, "adaptive", tmp_path, study="t")
    reference: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            reference.setdefault(channel.topic, []).append(json.loads(message.data))
    data = read_session(path)
    assert sum(map(len, reference.values())) > 8 * 25 * 6
    for topic, expected in reference.items():
        got = data.messages[topic]
        assert len(got) == len(expected), topic
        for want, have in zip(expected, got, strict=True):
            assert {k: v for k, v in have.items() if k in want} == want
    only = read_session(path, topics=["/control"])
    assert len(only.messages["/control"]) == 200 and only.messages["/plant/state"] == []
