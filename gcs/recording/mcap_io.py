"""MCAP writing and tolerant reading for flight recordings (layout: see :mod:`gcs.recording`)."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gcs.recording.foxglove import Derived, FoxgloveViews, SchemaDef
    from shared.messages import DropCounter

log = logging.getLogger(__name__)

ATTACHMENT_SUFFIX = "/@attachment"
PROFILE = ""
LIBRARY = "mavnav-gcs-record"


class RecordingError(ValueError):
    """A file that is not a readable recording (not MCAP, or broken before its first message)."""


@dataclass(frozen=True)
class Recorded:
    """One recorded Zenoh sample."""

    key: str
    payload: bytes
    encoding: str
    attachment: bytes | None
    log_time_ns: int
    publish_time_ns: int
    index: int


def _message_encoding(zenoh_encoding: str) -> str:
    return "json" if zenoh_encoding.split(";")[0] == "application/json" else zenoh_encoding


#: Channel metadata of a derived (Foxglove) channel; such channels are no recorded samples.
DERIVED_META = "derived_from"


class Recorder:
    """Appends samples to an MCAP file; closes chunks every ``flush_s`` so a crash loses little.

    With ``foxglove`` (the default) each sample is also turned into its Foxglove views on derived
    channels (:mod:`gcs.recording.foxglove`); what cannot be turned is counted in ``drops``.
    """

    def __init__(
        self,
        path: Path,
        metadata: dict[str, str] | None = None,
        flush_s: float = 0.5,
        chunk_size: int = 1 << 20,
        foxglove: bool = True,
        drops: DropCounter | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._w.add_metadata("mavnav", {k: str(v) for k, v in (metadata or {}).items()})
        self._w.flush()
        self._channels: dict[tuple[str, str], int] = {}
        self._att_channels: dict[str, int] = {}
        self._derived_channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._views: FoxgloveViews | None = None
        if foxglove:
            from gcs.recording.foxglove import FoxgloveViews

            self._views = FoxgloveViews(drops)
        self.count = 0
        self.flush_s = flush_s
        self._last_flush = time.monotonic()
        self.closed = False

    @property
    def bytes_written(self) -> int:
        return self._f.tell()

    def _channel(self, key: str, encoding: str) -> int:
        cid = self._channels.get((key, encoding))
        if cid is None:
            cid = self._w.register_channel(key, _message_encoding(encoding), 0, {"zenoh_encoding": encoding})
            self._channels[(key, encoding)] = cid
        return cid

    def _att_channel(self, key: str) -> int:
        cid = self._att_channels.get(key)
        if cid is None:
            cid = self._w.register_channel(
                key + ATTACHMENT_SUFFIX, "application/octet-stream", 0, {"attachment_of": key}
            )
            self._att_channels[key] = cid
        return cid

    def _schema(self, schema: SchemaDef) -> int:
        sid = self._schemas.get(schema.name)
        if sid is None:
            sid = self._w.register_schema(schema.name, schema.encoding, schema.data)
            self._schemas[schema.name] = sid
        return sid

    def _derived_channel(self, d: Derived, key: str) -> int:
        cid = self._derived_channels.get(d.topic)
        if cid is None:
            cid = self._w.register_channel(
                d.topic, d.schema.message_encoding, self._schema(d.schema), {DERIVED_META: key}
            )
            self._derived_channels[d.topic] = cid
        return cid

    @property
    def derived_count(self) -> int:
        """Messages written on derived (Foxglove) channels."""
        return 0 if self._views is None else self._views.count

    def add(
        self,
        key: str,
        payload: bytes,
        encoding: str = "zenoh/bytes",
        attachment: bytes | None = None,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
    ) -> None:
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        pt = t if publish_time_ns is None else int(publish_time_ns)
        # MCAP sequence numbers are 32-bit; the index only pairs a message with its attachment.
        seq = self.count & 0xFFFFFFFF
        self._w.add_message(self._channel(key, encoding), t, payload, pt, seq)
        if attachment is not None:
            self._w.add_message(self._att_channel(key), t, attachment, pt, seq)
        if self._views is not None:
            # After the sample and its attachment, with the same sequence and times: a file cut
            # anywhere still holds every sample whose views it holds.
            for d in self._views.derive(key, payload, attachment, pt):
                self._w.add_message(self._derived_channel(d, key), t, d.data, pt, seq)
        self.count += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        self._w.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer (a complete, indexed MCAP file)."""
        if self.closed:
            return
        self.closed = True
        self._w.finish()
        self._f.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _records(path: Path) -> Iterator[Any]:
    """MCAP records in file order, stopping quietly at a truncated or corrupt tail."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        head = f.read(8)
        if head[:5] != b"\x89MCAP":
            raise RecordingError(f"{path} is not an MCAP file")
        f.seek(0)
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        it = iter(reader.records)
        n = 0
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, IndexError, KeyError) as e:
                # A recorder killed mid-chunk leaves a partial record: everything before it stands.
                log.info(
                    "%s: stopped at a truncated or damaged tail after %d records (%s)",
                    path,
                    n,
                    type(e).__name__,
                )
                return
            except Exception as e:  # zstd and struct errors from inside a half-written chunk
                log.info(
                    "%s: stopped at a damaged tail after %d records (%s: %s)", path, n, type(e).__name__, e
                )
                return
            n += 1
            yield rec


def read_recording(path: str | Path) -> Iterator[Recorded]:
    """The recorded samples in recorded order, each with its attachment; works without a footer."""
    from mcap.records import Channel, Message

    p = Path(path)
    channels: dict[int, Channel] = {}
    pending: Recorded | None = None
    for rec in _records(p):
        if isinstance(rec, Channel):
            channels[rec.id] = rec
            continue
        if not isinstance(rec, Message):
            continue
        ch = channels.get(rec.channel_id)
        if ch is None or DERIVED_META in ch.metadata:
            # Derived channels (Foxglove views) are computed from samples, not samples themselves.
            continue
        if "attachment_of" in ch.metadata:
            if (
                pending is not None
                and pending.key == ch.metadata["attachment_of"]
                and pending.index == rec.sequence
            ):
                pending = Recorded(
                    pending.key,
                    pending.payload,
                    pending.encoding,
                    bytes(rec.data),
                    pending.log_time_ns,
                    pending.publish_time_ns,
                    pending.index,
                )
            continue
        if pending is not None:
            yield pending
        pending = Recorded(
            ch.topic,
            bytes(rec.data),
            ch.metadata.get("zenoh_encoding", ch.message_encoding),
            None,
            int(rec.log_time),
            int(rec.publish_time),
            int(rec.sequence),
        )
    if pending is not None:
        yield pending


def recording_info(path: str | Path) -> dict[str, Any]:
    """File metadata (``mavnav``), message counts per key (and per derived topic, ``derived``), time
    span and whether it was closed cleanly."""
    from mcap.records import Channel, Footer, Message, Metadata

    p = Path(path)
    meta: dict[str, str] = {}
    complete = False
    derived_topics: dict[int, str] = {}
    derived: dict[str, int] = {}
    for rec in _records(p):
        if isinstance(rec, Message):
            topic = derived_topics.get(rec.channel_id)
            if topic is not None:
                derived[topic] = derived.get(topic, 0) + 1
        elif isinstance(rec, Channel):
            if DERIVED_META in rec.metadata:
                derived_topics[rec.id] = rec.topic
        elif isinstance(rec, Metadata) and rec.name == "mavnav":
            meta = dict(rec.metadata)
        elif isinstance(rec, Footer):
            complete = True
    counts: dict[str, int] = {}
    first = last = None
    for r in read_recording(p):
        counts[r.key] = counts.get(r.key, 0) + 1
        first = r.log_time_ns if first is None else first
        last = r.log_time_ns
    span = 0.0 if first is None or last is None else (last - first) / 1e9
    return {
        "metadata": meta,
        "counts": counts,
        "messages": sum(counts.values()),
        "derived": derived,
        "span_s": span,
        "complete": complete,
    }


def keyspace_of(info: dict[str, Any]) -> str | None:
    """The ``<prefix>/<vehicle>`` base a recording was made under, if it says."""
    ks = info.get("metadata", {}).get("keyspace")
    if not ks:
        return None
    try:
        return str(json.loads(ks)["base"]) if ks.startswith("{") else str(ks)
    except (ValueError, KeyError):
        return None
