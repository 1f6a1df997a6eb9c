"""The control link's settings: endpoints checked when flags are parsed, a fast reconnection, and a
sender that drops what outlived its use instead of delivering a late burst after a stall."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from shared.transport import CONTROL_LINK_RETRY, EventSender, ZenohOptions, check_endpoint
from tests.conftest import REPO


@pytest.mark.parametrize(
    "good",
    ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/router.lan:7448", "udp/0.0.0.0:0", "tcp/h:1?x=1#y=2"],
)
def test_endpoints_that_zenoh_takes(good: str) -> None:
    assert check_endpoint(good) == good


@pytest.mark.parametrize(
    "bad", ["notanendpoint", "tcp/", "tcp/foo", "tcp/127.0.0.1:99999", "xyz/1.2.3.4:1", "tcp/:7447", "/a:1"]
)
def test_endpoints_refused_with_what_one_looks_like(bad: str) -> None:
    with pytest.raises(ValueError, match=re.escape("e.g. tcp/10.0.0.2:7447")):
        check_endpoint(bad)


@pytest.mark.parametrize("prog", [["gcs", "fly"], ["sim"], ["edge"]])
def test_a_bad_endpoint_flag_is_one_line_and_exit_2(prog: list[str]) -> None:
    r = subprocess.run(
        [sys.executable, "-m", *prog, "--connect", "notanendpoint"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "not a Zenoh endpoint: 'notanendpoint'" in errors[0], r.stderr


def test_sessions_retry_a_lost_endpoint_fast_unless_a_config_file_says_otherwise(tmp_path: Path) -> None:
    conf = ZenohOptions(connect=["tcp/127.0.0.1:7447"]).to_config()
    assert json.loads(conf.get_json("connect/retry")) == CONTROL_LINK_RETRY
    f = tmp_path / "z.json5"
    f.write_text("{connect: {retry: {period_init_ms: 2000, period_max_ms: 8000, period_increase_factor: 2}}}")
    conf = ZenohOptions(config_file=f).to_config()
    assert json.loads(conf.get_json("connect/retry"))["period_init_ms"] == 2000


class StallingPublisher:
    """A publisher whose first put hangs until released (a stalled send), then records arrivals."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.got: list[tuple[float, bytes]] = []

    def put(self, payload: bytes) -> None:
        if not self.entered.is_set():
            self.entered.set()
            self.release.wait(30)
        self.got.append((time.monotonic(), payload))


def test_a_stalled_sender_drops_stale_heartbeats_and_commands_instead_of_a_late_burst() -> None:
    pub = StallingPublisher()
    sender = EventSender(pub, "test control")
    period = 0.1
    try:
        sender.send(b"hb-0", life_s=period, label="heartbeat")
        assert pub.entered.wait(5)  # the sender is stuck in put from here
        for i in range(1, 11):  # 1 s of a 10 Hz heartbeat, an rc with its ttl, an event
            sender.send(b"hb-%d" % i, life_s=period, label="heartbeat")
            if i == 5:
                sender.send(b"rc", life_s=0.5, label="rc")
                sender.send(b"event")  # no life: a fact to report, however late
            time.sleep(period)
        sender.send(b"fresh", life_s=5.0, label="rc")  # margin: a loaded machine is slow to switch
        pub.release.set()
        assert sender.flush(5.0)
        sent = [p for _, p in pub.got]
        # The stalled put completes (it was on its way), then only what is still useful goes out.
        assert sent == [b"hb-0", b"event", b"fresh"], sent
        assert sender.stale_by == {"heartbeat": 10, "rc": 1}, sender.stale_by
        assert sender.stale == 11 and sender.dropped == 0
    finally:
        pub.release.set()
        sender.close(1.0)
