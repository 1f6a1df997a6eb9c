"""``python -m gcs replay FILE``: publish a recording back on the vehicle's keys.

Timing follows the recording's arrival times divided by ``--speed`` (``--speed 0``: as fast as
possible). Keys are remapped from the recorded ``<prefix>/<vehicle>`` to this run's
``--prefix``/``--vehicle``. Commands and the pilot's heartbeat are left out unless
``--include-commands``: replaying a flight must never fly a vehicle that happens to listen.

Only the recorded samples are published, each with its key, payload, encoding and attachment as
recorded; the derived Foxglove topics of the file (``<key>/@image``, ``@json``, ...) are views of
those samples, not samples, and are never published (:func:`gcs.recording.read_recording` skips
them).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from shared.lifecycle import stop_on_signals
from shared.transport import add_zenoh_args

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "file", type=Path, metavar="FILE", help="an .mcap recording (a truncated one is fine)"
    )
    parser.add_argument(
        "--speed", type=float, default=1.0, help="playback speed factor; 0 = as fast as possible (default: 1)"
    )
    parser.add_argument(
        "--include-commands",
        action="store_true",
        help="also publish recorded cmd and heartbeat messages (dangerous)",
    )
    parser.add_argument(
        "--wait-subscribers",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S for a subscriber to the camera key before starting (default: 5; 0 = do not wait)",
    )
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh
    from tqdm import tqdm

    from gcs.recording import RecordingError, read_recording, recording_info
    from gcs.recording.mcap_io import keyspace_of
    from shared.transport import ZenohOptions, declare_alive, keyspace_from_args, open_session, wait_matching

    if args.speed < 0:
        log.error("--speed must be >= 0")
        return 2
    if not args.file.is_file():
        log.error("no such recording: %s", args.file)
        return 2
    try:
        info = recording_info(args.file)
    except RecordingError as e:
        log.error("%s", e)
        return 2
    keys = keyspace_from_args(args)
    src = keyspace_of(info) or keys.base
    # Commands (``cmd/<source>``, and version 1's single ``cmd``) and heartbeats are not replayed
    # unless asked: a replay must never fly a vehicle listening on the same keys.
    commanding = (f"{src}/cmd", f"{src}/heartbeat")

    def skipped(key: str) -> bool:
        return not args.include_commands and any(key == k or key.startswith(k + "/") for k in commanding)

    log.info(
        "%s: %d messages over %.1f s%s; %s -> %s",
        args.file,
        info["messages"],
        info["span_s"],
        "" if info["complete"] else " (no footer: the recorder did not close it)",
        src,
        keys.base,
    )
    stop = stop_on_signals("stopping the replay")
    with open_session(ZenohOptions.from_args(args)) as session:
        token = declare_alive(session, keys, "gcs")
        pubs: dict[str, zenoh.Publisher] = {}

        def publisher(key: str) -> zenoh.Publisher:
            pub = pubs.get(key)
            if pub is None:
                # Replay is a stream of facts, not a queue to drain: block rather than drop.
                pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                pubs[key] = pub
            return pub

        if args.wait_subscribers > 0:
            cam = publisher(keys.camera())
            if not wait_matching(cam, args.wait_subscribers):
                log.warning(
                    "no subscriber to %s after %.1f s: publishing anyway",
                    keys.camera(),
                    args.wait_subscribers,
                )
        sent = 0
        bar = tqdm(
            total=info["messages"], desc="replay", unit="msg", disable=args.no_progress, dynamic_ncols=True
        )
        try:
            while not stop.is_set():
                t_wall0 = time.monotonic()
                t_rec0: int | None = None
                for r in read_recording(args.file):
                    if stop.is_set():
                        break
                    if skipped(r.key):
                        continue
                    key = keys.base + r.key[len(src) :] if r.key.startswith(src + "/") else r.key
                    if t_rec0 is None:
                        t_rec0 = r.log_time_ns
                    if args.speed > 0:
                        due = t_wall0 + (r.log_time_ns - t_rec0) / 1e9 / args.speed
                        while not stop.is_set() and (left := due - time.monotonic()) > 0:
                            stop.wait(min(left, 0.1))
                    publisher(key).put(
                        r.payload, encoding=zenoh.Encoding(r.encoding), attachment=r.attachment
                    )
                    sent += 1
                    bar.update(1)
                if not args.loop:
                    break
                bar.reset()
        finally:
            bar.close()
            for pub in pubs.values():
                pub.undeclare()
            token.undeclare()
    log.info("replayed %d messages from %s", sent, args.file)
    return 0
