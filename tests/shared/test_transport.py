from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from shared.keys import Keyspace
from shared.transport import (
    Newest,
    PeerTimeout,
    ZenohOptions,
    open_session,
    wait_for_peers,
    wait_matching,
    wait_until,
)
from tests.conftest import free_port, reliable_publisher

KEYS = Keyspace()


def test_newest_keeps_only_the_latest_sample(zenoh_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = zenoh_pair
    newest = Newest(b, KEYS.camera())
    pub = reliable_publisher(a, KEYS.camera())
    assert wait_matching(pub, 5.0)
    for i in range(50):
        pub.put(b"frame-%d" % i)
    # Wait for the last one to land; everything before it was overwritten, never queued.
    got: list[bytes] = []
    assert wait_until(lambda: _drain(newest, got) and got[-1] == b"frame-49", 5.0)
    assert len(got) < 50
    assert newest.take() is None
    newest.close()


def _drain(n: Newest, into: list[bytes]) -> bool:
    s = n.take()
    if s is not None:
        into.append(s.payload.to_bytes())
    return bool(into)


def test_no_peer_fails_loudly_after_deadline() -> None:
    # A connect endpoint where nothing listens: Zenoh opens the session anyway, with zero peers.
    s = open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{free_port()}"], multicast=False))
    try:
        t0 = time.monotonic()
        with pytest.raises(PeerTimeout, match="--connect"):
            wait_for_peers(s, 0.5, what="the simulator")
        assert time.monotonic() - t0 < 2.0
    finally:
        s.close()


def test_config_file_and_flags_compose(tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "z.json5"
    cfg.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
    opts = ZenohOptions(config_file=cfg, listen=[f"tcp/127.0.0.1:{port}"], multicast=False)
    with (
        open_session(opts) as a,
        open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"], multicast=False)) as b,
    ):
        wait_for_peers(b, 5.0)
        assert a.info.zid() != b.info.zid()
    with pytest.raises(FileNotFoundError, match="not found"):
        ZenohOptions(config_file=tmp_path / "missing.json5").to_config()
