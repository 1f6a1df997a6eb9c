"""``shared.trainproto``: the remote training protocol's encode/decode round trips and bad input.

Pure data in and out (no Zenoh here: tests/sim/test_worker.py runs the protocol over real
sessions between real processes). A malformed message must raise ``ProtocolError`` at once.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared import trainproto as tp

SHAPE = (1, 128, 128)


def _codec() -> tp.ObsCodec:
    return tp.ObsCodec(SHAPE, np.uint8)


def _obs(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, SHAPE, dtype=np.uint8)


def test_requests_round_trip_and_keep_the_v1_bytes() -> None:
    raw = tp.encode_reset_request(7, {"layout_seed": 3}, "me")
    # The exact v1 bytes: an older worker or trainer on the other end still understands them.
    assert raw == json.dumps({"v": 1, "seed": 7, "options": {"layout_seed": 3}, "client": "me"}).encode()
    assert tp.decode_reset_request(raw) == tp.ResetRequest(seed=7, options={"layout_seed": 3}, client="me")
    assert tp.decode_reset_request(tp.encode_reset_request(None, None, "me")).seed is None
    assert tp.decode_reset_request(b"") == tp.ResetRequest(seed=None, options={}, client=None)
    step = tp.encode_step_request(np.int64(24), "me")  # type: ignore[arg-type]
    assert step == b'{"v": 1, "action": 24, "client": "me"}'
    assert tp.decode_step_request(step) == tp.StepRequest(action=24, client="me")
    tp.decode_info_request(tp.encode_info_request())
    tp.decode_info_request(None)  # an empty info query is fine (a person asking by hand)


def test_info_reply_round_trip() -> None:
    low = np.zeros(SHAPE, np.uint8)
    space = tp.SpaceDesc.of(SHAPE, np.uint8, low, low + 255)
    assert (space.low, space.high) == (0, 255)  # uniform bounds travel as one number
    raw = tp.encode_info_reply(
        {"env_id": "sim:MavNav-v0", "env_kwargs": {"arena": "hallway"}}, space, 49, pid=12, client=None
    )
    info, whole = tp.decode_info_reply(raw)
    assert info.env_id == "sim:MavNav-v0" and info.env_kwargs == {"arena": "hallway"}
    assert info.n_actions == 49 and info.observation_space == space
    assert info.extra == {"pid": 12, "client": None}
    assert whole["v"] == 1 and whole["observation_space"]["shape"] == list(SHAPE)
    # A non-uniform bound travels as a list and comes back as an array of the shape.
    hi = np.arange(6, dtype=np.float32).reshape(2, 3) + 1
    sp = tp.SpaceDesc.of((2, 3), np.float32, 0.0, hi)
    back = tp.SpaceDesc.from_json(json.loads(json.dumps(sp.to_json())))
    assert isinstance(back.high, np.ndarray) and np.array_equal(back.high, hi) and back.low == 0.0


def test_reset_and_step_replies_round_trip() -> None:
    c = _codec()
    o = _obs(0)
    payload, att = tp.encode_reset_reply(c, o, {"pose": (1.0, np.float32(2.0)), "n": np.int64(3)})
    obs, info = tp.decode_reset_reply(c, payload, att)
    assert np.array_equal(obs, o) and info == {"pose": [1.0, 2.0], "n": 3}
    obs.flags.writeable = True  # a copy, not a view of the payload

    payload, att = tp.encode_step_reply(c, o, np.float32(1.5), False, False, {"steps": 1})  # type: ignore[arg-type]
    r = tp.decode_step_reply(c, payload, att)
    assert np.array_equal(r.obs, o) and r.reward == 1.5 and r.info == {"steps": 1}
    assert r.terminal_obs is None and not (r.terminated or r.truncated)

    # The episode ended: the worker auto-resets; the new first observation comes first.
    new = _obs(1)
    payload, att = tp.encode_step_reply(c, o, -1.0, True, False, {}, new, {"arena": "a"})
    r = tp.decode_step_reply(c, payload, att)
    assert np.array_equal(r.obs, new) and r.terminal_obs is not None and np.array_equal(r.terminal_obs, o)
    assert r.terminated and not r.truncated and r.reset_info == {"arena": "a"}


@pytest.mark.parametrize(
    "raw, match",
    [
        (b"\xff\xfe", "not JSON"),
        (b"{nope", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"v": 2, "action": 1}', "protocol v2"),
        (b'{"v": 1}', "'action' must be an integer"),
        (b'{"v": 1, "action": "3"}', "'action' must be an integer"),
        (b'{"v": 1, "action": true}', "'action' must be an integer"),
        (b'{"v": 1, "action": 3, "client": 5}', "'client' must be a string"),
        (b"", "empty"),
    ],
)
def test_bad_step_requests(raw: bytes, match: str) -> None:
    with pytest.raises(tp.ProtocolError, match=match):
        tp.decode_step_request(raw)


def test_bad_reset_requests() -> None:
    with pytest.raises(tp.ProtocolError, match="'seed' must be an integer"):
        tp.decode_reset_request(b'{"v": 1, "seed": 1.5}')
    with pytest.raises(tp.ProtocolError, match="'options' must be a JSON object"):
        tp.decode_reset_request(b'{"v": 1, "options": [1]}')
    with pytest.raises(tp.ProtocolError, match="protocol v0"):
        tp.decode_info_request(b'{"v": 0}')


def test_bad_replies_are_clear_errors() -> None:
    c = _codec()
    good_payload, good_att = tp.encode_step_reply(c, _obs(0), 0.0, False, False, {})
    att = json.loads(good_att)
    no_v = json.dumps({k: v for k, v in att.items() if k != "v"}).encode()
    cases: list[tuple[bytes, bytes | None, str]] = [
        (good_payload, None, "empty"),
        (good_payload, b"not json", "not JSON"),
        (good_payload, json.dumps({**att, "v": 9}).encode(), "protocol v9"),
        (good_payload, no_v, "no protocol version"),
        (good_payload, json.dumps({**att, "reward": None}).encode(), "'reward' must be a number"),
        (good_payload, json.dumps({**att, "terminated": 1}).encode(), "'terminated' must be true or false"),
        (good_payload, json.dumps({**att, "info": [1]}).encode(), "'info' must be a JSON object"),
        (good_payload[:-1], good_att, "expected 1 x 16384"),
        (good_payload + b"\0", good_att, "expected 1 x 16384"),
        # Ended, but the terminal observation is missing.
        (good_payload, json.dumps({**att, "truncated": True}).encode(), "expected 2 x 16384"),
    ]
    for payload, attachment, match in cases:
        with pytest.raises(tp.ProtocolError, match=match):
            tp.decode_step_reply(c, payload, attachment)
    with pytest.raises(tp.ProtocolError, match="expected 1 x 16384"):
        tp.decode_reset_reply(c, b"", tp.encode_reset_reply(c, _obs(0), {})[1])
    with pytest.raises(tp.ProtocolError, match="no protocol version"):
        tp.decode_reset_reply(c, good_payload, b"{}")


def test_bad_info_replies() -> None:
    space = tp.SpaceDesc.of(SHAPE, np.uint8, 0, 255).to_json()
    good = {"v": 1, "env_id": "x", "env_kwargs": {}, "observation_space": space, "n_actions": 49}
    tp.decode_info_reply(json.dumps(good).encode())
    bad: list[tuple[dict[str, object], str]] = [
        ({**good, "v": 2}, "protocol v2"),
        ({k: v for k, v in good.items() if k != "observation_space"}, "no 'observation_space'"),
        ({**good, "n_actions": 0}, "must be positive"),
        ({**good, "n_actions": "49"}, "'n_actions' must be an integer"),
        ({**good, "observation_space": {**space, "shape": [1, -1]}}, "positive integers"),
        ({**good, "observation_space": {**space, "dtype": "nope"}}, "bad 'dtype'"),
        ({**good, "observation_space": {**space, "low": [0, 1]}}, "does not fit shape"),
        ({**good, "observation_space": {**space, "high": "255"}}, "'high' must be a number or a list"),
    ]
    for body, match in bad:
        with pytest.raises(tp.ProtocolError, match=match):
            tp.decode_info_reply(json.dumps(body).encode())
    with pytest.raises(tp.ProtocolError, match="empty"):
        tp.decode_info_reply(b"")


def test_codec_refuses_a_wrong_shape_on_encode() -> None:
    with pytest.raises(ValueError, match="space says"):
        _codec().encode(np.zeros((3, 128, 128), np.uint8))
