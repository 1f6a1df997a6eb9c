"""``python -m gcs record --out FILE``: record every message of a vehicle (``<prefix>/<vid>/**``) to MCAP.

Stops at ``--duration``, at the ``--max-mb`` size cap, or on SIGINT/SIGTERM, and then writes the
file's summary and footer. Chunks are flushed every ``--flush-s``, so even SIGKILL leaves a
readable file (``python -m gcs replay`` and :func:`gcs.recording.read_recording` read it).

Besides the samples themselves (byte for byte: ``gcs replay`` republishes them), the file holds
Foxglove views derived from them: the camera and the pilot's view as images, the simulator's pose
in the 3D panel, the decisions as a heat map, every JSON message with a JSON Schema (topics and
why they are separate: :mod:`gcs.recording.foxglove`). Foxglove opens the file as it is;
``--no-foxglove`` writes the samples alone (the camera is then not stored twice). A sample that
does not decode gets no view and is counted, and is recorded all the same.

A sample over its key's size limit (``shared.keys.PAYLOAD_LIMITS``) is dropped and counted before
it is copied, and at most ``MAX_QUEUED_BYTES`` wait for the writer: a flood (or a slow disk)
costs dropped samples, never unbounded memory.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from shared.lifecycle import exit_watchdog, stop_on_signals
from shared.transport import add_zenoh_args

log = logging.getLogger(__name__)

#: Samples waiting for the writer, in payload bytes; beyond it new ones are dropped (counted).
MAX_QUEUED_BYTES = 64 * 1024 * 1024


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, metavar="FILE", help="the .mcap file to write")
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after this many seconds (default: until Ctrl-C)"
    )
    parser.add_argument(
        "--max-mb", type=float, default=2048.0, help="stop when the file reaches this size (default: 2048 MB)"
    )
    parser.add_argument(
        "--flush-s", type=float, default=0.5, help="close and flush a chunk this often (default: 0.5 s)"
    )
    parser.add_argument(
        "--no-foxglove",
        action="store_true",
        help="record the samples only, without the derived Foxglove topics (smaller: one camera copy)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    import json
    import queue
    import threading

    import zenoh
    from tqdm import tqdm

    from gcs.recording import Recorder
    from shared.messages import DropCounter
    from shared.transport import (
        ZenohOptions,
        declare_alive,
        keyspace_from_args,
        open_session,
        safe_callback,
        sample_sent_ns,
    )

    keys = keyspace_from_args(args)
    stop = stop_on_signals("closing the recording")
    reason = "interrupted"

    # The Zenoh callback only queues: writing (and compressing) happens on this thread.
    q: queue.SimpleQueue[tuple[str, bytes, str, bytes | None, int, int | None]] = queue.SimpleQueue()
    drops = DropCounter("record", log)
    # Samples that decode into no Foxglove view: recorded all the same, so counted apart.
    view_drops = DropCounter("record (Foxglove views)", log)
    queued = [0]  # payload bytes in q
    queued_lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        n = len(s.payload)
        with queued_lock:
            if queued[0] + n > MAX_QUEUED_BYTES:
                drops.drop("backlog", f"writer {queued[0]} bytes behind: sample on {s.key_expr} dropped")
                return
            queued[0] += n
        att = s.attachment
        q.put(
            (
                str(s.key_expr),
                s.payload.to_bytes(),
                str(s.encoding),
                None if att is None else att.to_bytes(),
                time.time_ns(),
                sample_sent_ns(s),
            )
        )

    def take(item: tuple[str, bytes, str, bytes | None, int, int | None]) -> None:
        with queued_lock:
            queued[0] -= len(item[1])
        rec.add(*item)

    meta = {
        "keyspace": json.dumps({"base": keys.base, "prefix": keys.prefix, "vehicle": keys.vehicle}),
        "recorder": "python -m gcs record",
        "started_ns": str(time.time_ns()),
    }
    cap = int(args.max_mb * 1024 * 1024)
    with open_session(ZenohOptions.from_args(args)) as session:
        token = declare_alive(session, keys, "gcs")
        sub = session.declare_subscriber(keys.all(), safe_callback(on_sample, drops))
        log.info("recording %s to %s", keys.all(), args.out)
        rec = Recorder(args.out, meta, flush_s=args.flush_s, foxglove=not args.no_foxglove, drops=view_drops)
        t0 = time.monotonic()
        bar = tqdm(desc="record", unit="msg", disable=args.no_progress, dynamic_ncols=True)
        failed = True  # until the loop ends without an exception
        try:
            while not stop.is_set():
                if args.duration is not None and time.monotonic() - t0 >= args.duration:
                    reason = "duration"
                    break
                if rec.bytes_written >= cap:
                    reason = f"size cap of {args.max_mb:g} MB"
                    break
                try:
                    # Never a blocking get with a timeout here, in the thread signals land in: a
                    # lock wait with a timeout that a signal handler interrupts late can resume
                    # with a negative remaining timeout, which CPython 3.11 reads as "for ever" (the
                    # recorder hung after SIGINT, 1 in 7 tries). time.sleep recomputes and returns.
                    item = q.get_nowait()
                except queue.Empty:
                    rec.maybe_flush()
                    time.sleep(0.02)
                    continue
                take(item)
                bar.update(1)
                if rec.count % 50 == 0:
                    bar.set_postfix(MB=f"{rec.bytes_written / 1e6:.1f}")
            failed = False
        finally:
            # The file is finished before any Zenoh teardown (undeclare, close), which waits on
            # the network and on callbacks: if that stalls, the recording is already complete.
            # What is queued now is written; what arrives later only fills a queue nobody reads.
            while True:
                try:
                    take(q.get_nowait())
                except queue.Empty:
                    break
            rec.close()
            bar.close()
            log.info(
                "stopped (%s): %d messages (and %d on Foxglove topics), %.1f MB in %s",
                stop.signal_name or reason,
                rec.count,
                rec.derived_count,
                args.out.stat().st_size / 1e6,
                args.out,
            )
            if drops.total:
                log.warning("dropped samples: %s", dict(drops.counts))
            if view_drops.total:
                log.warning(
                    "samples recorded without a Foxglove view (they did not decode): %s",
                    dict(view_drops.counts),
                )
            # Nothing is left to lose: a teardown that stalls (seen once on a loaded CI machine,
            # cause unknown) must not keep the recorder running; the watchdog says so and exits.
            exit_watchdog(10.0, int(failed), "the recording is complete")
            sub.undeclare()
            token.undeclare()
    return 0
