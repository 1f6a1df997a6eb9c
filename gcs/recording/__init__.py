"""Flight recordings: every message of a vehicle in an MCAP file, and reading them back.

File layout (MCAP, the robotics log format Foxglove opens):
- one channel per (key, Zenoh encoding), topic = the Zenoh key (e.g. ``mav/mav0/camera``),
  ``message_encoding`` ``json`` for JSON payloads, else the Zenoh encoding (``image/jpeg``, ...),
  channel metadata ``{"zenoh_encoding": ...}``, no schema: the samples byte for byte, what
  ``gcs replay`` republishes;
- a message's Zenoh attachment (e.g. the camera header) goes on a sibling channel, topic
  ``<key>/@attachment``, metadata ``{"attachment_of": <key>}``, with the same ``sequence`` (the
  record's index in the file) and times, so each attachment pairs exactly with its message;
- ``log_time`` = arrival at the recorder (ns since the epoch, its clock), ``publish_time`` = the
  sender's Zenoh timestamp when it has one, else the arrival;
- derived Foxglove channels (unless recorded with ``--no-foxglove``): images, poses, transforms
  and JSON with JSON Schemas computed from the samples, topics ``<key>/@<view>``, metadata
  ``{"derived_from": <key>}``, with the same ``sequence`` and times as their sample; readers of
  samples (:func:`read_recording`, so ``gcs replay``) skip them. Topics, schemas and why they are
  apart from the samples: :mod:`gcs.recording.foxglove`. Files made before them have none and read
  the same;
- file metadata ``mavnav`` (``keyspace``, ``recorder``, ``started_ns``).

Crash safety: chunks (zstd) are closed and flushed to the file every ``flush_s`` (0.5 s by
default), so a recorder killed with SIGKILL loses at most that much; :func:`read_recording`
reads a file without its summary and footer (stopping cleanly at a truncated tail).
"""

from gcs.recording.mcap_io import Recorded, Recorder, RecordingError, read_recording, recording_info

__all__ = ["Recorded", "Recorder", "RecordingError", "read_recording", "recording_info"]
