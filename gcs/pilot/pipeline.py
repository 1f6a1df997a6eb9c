"""One decision: camera sample -> RGB -> depth -> 128x128 view -> action, with per-stage timing.

:class:`FrameSlot` keeps only the newest camera sample (a ring of one, like
:class:`shared.transport.Newest`) but is fed by a Zenoh callback so it also knows each sample's
arrival time on this machine's clock (for the frame-received-to-command latency and for the 0.5 s
staleness rule) and exactly how many samples were overwritten unread, and a waiter wakes on
arrival instead of polling.

:class:`Pipeline` turns a :class:`Frame` into a :class:`Decided`; anything wrong with the input
(corrupt JPEG, wrong size, bad header, a depth backend that cannot answer) is dropped and counted
in a :class:`shared.messages.DropCounter`, never raised: the flight goes on with the next frame.
A device failure (a CUDA error or out of memory, :func:`gcs.device.is_device_error`) in depth or
in the policy drops the frame the same way and is kept in :attr:`Pipeline.device_error` until a
frame goes through again: the pilot hovers on it at once and says why (hold ``device_error``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np
import zenoh

from gcs.device import is_device_error
from gcs.pilot.reflex import KeepLast, Reflex, Reflexed, needs_metric
from shared.camera import decode_jpeg
from shared.keys import ATTACHMENT_LIMIT, payload_limit
from shared.messages import CameraHeader, DropCounter, MessageError, decode
from shared.transport import safe_callback
from shared.view import DEFAULT_CONTRACT, ViewContract, check_view_source, depth_to_view, view_to_uint8

log = logging.getLogger(__name__)


class Actor(Protocol):
    """What the pilot needs from a policy: the learnt one or the heuristic."""

    @property
    def name(self) -> str: ...

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        """(action 0..48, the 49 probabilities) for one (128, 128) uint8 view."""
        ...


class Depth(Protocol):
    """The depth backend interface of :mod:`gcs.depth` (``make_backend``)."""

    name: str
    kind: Any
    span_min: float

    def estimate(self, rgb: np.ndarray) -> np.ndarray: ...


@dataclass
class Frame:
    """One camera sample as it arrived."""

    payload: bytes
    attachment: bytes | None
    #: time.monotonic_ns() at arrival on this machine.
    arrival_ns: int
    #: Arrival count (1, 2, ...), for "is this a newer frame than the one I used".
    index: int
    #: Set (``(kind, reason)``) when the sample was refused on arrival, before it was copied (over
    #: the key's size limit): it still counts as a frame that arrived, unusable (``bad_frames``).
    refused: tuple[str, str] | None = None


class FrameSlot:
    """Newest camera sample only; ``wait_newer`` blocks until one newer than a given index arrives."""

    def __init__(self, session: zenoh.Session, key: str, drops: DropCounter | None = None) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._taken_index = 0
        self.received = 0
        #: Samples replaced before anyone took them (stale frames dropped, never queued).
        self.overwritten = 0
        self._limit = payload_limit(key)
        #: What the callback itself failed on (the size refusals go to the pipeline, with the frame).
        self.drops = drops or DropCounter("pilot frames", log)
        # The size checks are done here, not by safe_callback, so that a refused sample still
        # shows as an arrival (the pilot then holds for "bad frames", not "no frame").
        big = 1 << 62
        self._sub = session.declare_subscriber(
            key, safe_callback(self._on, self.drops, max_bytes=big, max_attachment=big)
        )

    def _on(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: copy out and return, never block.
        arrival = time.monotonic_ns()
        att = sample.attachment
        n, n_att = len(sample.payload), 0 if att is None else len(att)
        refused: tuple[str, str] | None = None
        if n > self._limit:
            refused = ("too_large", f"camera payload of {n} bytes is over its {self._limit}-byte limit")
        elif n_att > ATTACHMENT_LIMIT:
            refused = ("attachment_too_large", f"camera attachment of {n_att} bytes, over {ATTACHMENT_LIMIT}")
        payload = b"" if refused else sample.payload.to_bytes()
        attachment = None if att is None or refused else att.to_bytes()
        with self._cond:
            self.received += 1
            if self._frame is not None and self._frame.index > self._taken_index:
                self.overwritten += 1
            self._frame = Frame(payload, attachment, arrival, self.received, refused)
            self._cond.notify_all()

    def latest(self) -> Frame | None:
        with self._cond:
            return self._frame

    def take_newer(self, after_index: int, timeout_s: float) -> Frame | None:
        """The newest frame with ``index > after_index``, waiting up to ``timeout_s``; None if none."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame is None or self._frame.index <= after_index:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            self._taken_index = max(self._taken_index, self._frame.index)
            return self._frame

    def skip_all(self) -> None:
        """Count whatever is waiting as taken (e.g. frames captured during a move)."""
        with self._cond:
            if self._frame is not None and self._frame.index > self._taken_index:
                self.overwritten += 1
                self._taken_index = self._frame.index

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class Decided:
    """A decision and where its time went (ms)."""

    action: int
    probs: np.ndarray
    view_u8: np.ndarray
    frame_seq: int
    frame: Frame
    latency_ms: dict[str, float] = field(default_factory=dict)
    #: What the reflex made of the policy's move (None: no reflex). ``action`` is then the move to
    #: fly (the policy's, or the one a veto chose); a ``turn`` flies ``reflex.turn_deg`` in place.
    reflex: Reflexed | None = None
    #: The policy's own move, before the reflex.
    policy_action: int = -1


def _ms(t0: int, t1: int) -> float:
    return (t1 - t0) / 1e6


class Pipeline:
    """decode -> depth -> view -> policy, dropping bad input (counted) instead of failing."""

    def __init__(
        self, depth: Depth, actor: Actor, drops: DropCounter | None = None, reflex: Reflex | None = None
    ) -> None:
        #: The reflex between policy and vehicle (``gcs.pilot.reflex``); it reads the metric depth
        #: each view is made from, so a depth backend without metres is refused here.
        self.reflex = reflex
        self._kept: KeepLast | None = None
        if reflex is not None:
            needs_metric(depth, f"depth backend {getattr(depth, 'name', '?')!r}")
            depth = self._kept = KeepLast(depth)
        self.depth = depth
        self.actor = actor
        #: The view the actor was trained on (a learnt policy's contract; the heuristic: version 1).
        self.view: ViewContract = getattr(actor, "view", DEFAULT_CONTRACT)
        # A view this depth cannot make (version 2 on relative depth) is refused before take-off,
        # not dropped frame by frame in the air.
        check_view_source(self.view, depth.kind, f"depth backend {getattr(depth, 'name', '?')!r}")
        self.drops = drops or DropCounter("pilot frames", log)
        self.processed = 0
        #: Set to sample actions (seeded) instead of taking the most likely one.
        self.rng: np.random.Generator | None = None
        #: The latest device failure (``"policy: RuntimeError: CUDA error: ..."``) while no frame
        #: has gone through since; None when the last frame decided cleanly.
        self.device_error: str | None = None

    def _failed(self, stage: str, e: Exception) -> str:
        """The drop kind of a depth or policy failure; a device failure is also kept for the pilot."""
        text = f"{type(e).__name__}: {e}"
        if is_device_error(e):
            self.device_error = f"{stage}: {text}"[:300]
            return f"{stage}_device_error"
        return _failure_kind(stage, e)

    def warm_up(self, frames: int = 3, hw: tuple[int, int] = (720, 960)) -> float:
        """Run depth and policy on ``frames`` dummy frames (the Tello's 960x720 by default); ms taken.

        The first calls on a GPU pay for the CUDA context, cuDNN's kernel choice and the allocator
        (hundreds of ms): paid here, before take-off, not on the first decision in the air. A
        backend that has nothing to compute before its first input (``sim-truth``, which raises
        ``TruthUnavailableError``) is skipped; any other failure is raised.
        """
        t0 = time.perf_counter()
        rgb = np.full((*hw, 3), 128, np.uint8)
        view = np.full((128, 128), 128, np.uint8)
        skip_depth = False
        for _ in range(frames):
            if not skip_depth:
                try:
                    self.depth.estimate(rgb)
                except Exception as e:
                    if "Unavailable" not in type(e).__name__:
                        raise
                    skip_depth = True
            self.actor.act(view)
        return 1e3 * (time.perf_counter() - t0)

    def decide(self, frame: Frame) -> Decided | None:
        t_start = time.monotonic_ns()
        if frame.refused is not None:
            self.drops.drop(*frame.refused)
            return None
        made = frame_view(frame.payload, frame.attachment, self.depth, self.drops, self._failed, self.view)
        if made is None:
            return None
        view, header, (t_dec, t_depth, t_view) = made
        try:
            action, probs = self.actor.act(view, self.rng)
        except RuntimeError as e:
            # torch reports CUDA failures (and its other run-time failures) as RuntimeError: drop
            # the frame and let the pilot hover, never crash mid-air. Other types are bugs: raised.
            self.drops.drop(self._failed("policy", e), f"{type(e).__name__}: {e}")
            return None
        t_pol = time.monotonic_ns()
        reflexed: Reflexed | None = None
        policy_action = int(action)
        if self.reflex is not None and self._kept is not None and self._kept.last is not None:
            reflexed = self.reflex(policy_action, probs, self._kept.last)
            action = reflexed.action
        self.processed += 1
        self.device_error = None
        lat = {
            "wait": _ms(frame.arrival_ns, t_start),
            "decode": _ms(t_start, t_dec),
            "depth": _ms(t_dec, t_depth),
            "view": _ms(t_depth, t_view),
            "policy": _ms(t_view, t_pol),
        }
        if self.reflex is not None:
            lat["reflex"] = _ms(t_pol, time.monotonic_ns())
        return Decided(action, probs, view, header.seq if header else 0, frame, lat, reflexed, policy_action)


def _failure_kind(stage: str, e: Exception) -> str:
    if stage == "depth" and "Unavailable" in type(e).__name__:
        return "depth_unavailable"
    return f"{stage}_error"


def frame_view(
    payload: bytes,
    attachment: bytes | None,
    depth: Depth,
    drops: DropCounter,
    failure_kind: Callable[[str, Exception], str] = _failure_kind,
    view: ViewContract = DEFAULT_CONTRACT,
) -> tuple[np.ndarray, CameraHeader | None, tuple[int, int, int]] | None:
    """A camera sample -> the policy's (128, 128) uint8 view: the pilot's one path from frame to view.

    Returns the view, the decoded header and the ``time.monotonic_ns()`` marks after decoding, depth
    and view; None (the reason counted in ``drops``, a depth failure under ``failure_kind("depth", e)``)
    for anything wrong with the input. Training and
    evaluation on estimated depth call this too (``gcs.train.estimated``), so the policy learns on
    exactly the view it will fly on.
    """
    header: CameraHeader | None = None
    if attachment is not None:
        try:
            header = decode(attachment, CameraHeader, ATTACHMENT_LIMIT)
        except MessageError as e:
            drops.drop(f"header_{e.kind}", e.reason)
            return None
    try:
        rgb = decode_jpeg(payload, header)
    except MessageError as e:
        drops.drop(e.kind, e.reason)
        return None
    t_dec = time.monotonic_ns()
    try:
        raw = depth.estimate(rgb)
    except Exception as e:  # any backend failure drops this frame, never the flight
        drops.drop(failure_kind("depth", e), f"{type(e).__name__}: {e}")
        return None
    t_depth = time.monotonic_ns()
    try:
        made = view_to_uint8(depth_to_view(raw, depth.kind, depth.span_min, contract=view))
    except ValueError as e:
        drops.drop("view_error", str(e))
        return None
    return made, header, (t_dec, t_depth, time.monotonic_ns())


def encode_view_png(view_u8: np.ndarray) -> bytes:
    """The ``depth`` key's payload: the 128x128 uint8 view as a grayscale PNG (255 = nearest)."""
    ok, buf = cv2.imencode(".png", view_u8)
    if not ok:
        raise ValueError("PNG encoding failed")
    return bytes(buf.tobytes())


def view_of_rgb(rgb: np.ndarray, depth: Depth, view: ViewContract = DEFAULT_CONTRACT) -> np.ndarray:
    """An RGB frame already in memory -> the policy view (no camera codec; raises on failure)."""
    return view_to_uint8(depth_to_view(depth.estimate(rgb), depth.kind, depth.span_min, contract=view))
