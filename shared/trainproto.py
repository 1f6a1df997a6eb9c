"""The remote training worker's wire protocol (version 1), written once for both sides.

The trainer side is ``gcs/train/remote.py`` (``ZenohVecEnv``), the worker side ``sim/worker.py``
(``python -m sim worker``); both encode and decode through this module only, so they cannot drift.
Light on purpose (numpy and the standard library's json): no gymnasium, torch or pybullet here.

Keys are ``shared.keys.TrainKeys(pool)``; ``n`` is the worker's number.

- ``info(n)``: query payload JSON ``{"v"}`` (or empty); reply payload JSON ``{"v", "env_id",
  "env_kwargs", "observation_space": {"shape", "dtype", "low", "high"}, "n_actions", "pid",
  "host", "client", "steps", "policy_settings"}`` (``policy_settings``: the env's
  ``shared.policy_settings.PolicySettings.to_dict()``, when it declares them; the trainer stamps
  its contract from it). A uniform bound travels as one number.
- ``reset(n)``: query payload JSON ``{"v", "seed": int|null, "options": {...}, "client": str,
  "frames": {"width", "height", "jpeg_quality"} (optional)}``; reply payload = the observation's
  raw bytes (C order), attachment JSON ``{"v", "info", "frames": bool}``.
- **Frames** (``frames`` in a reset request, a worker whose info reply says ``"ships_frames":
  true``): from that reset on, the worker ships the camera frame instead of its observation: the
  RGB rendered at ``width`` x ``height`` at the same pose, as a JPEG of ``jpeg_quality`` (what
  ``python -m sim`` would stream), each one prefixed with its length as 4 bytes big-endian
  (:class:`FrameCodec`), and says ``"frames": true`` in each reply's attachment. The trainer side
  turns each frame into the policy's view with its own depth estimator (``gcs.train.remote``), so
  a worker needs no estimator, and a GPU trainer runs it on its GPU. A reset without ``frames``
  goes back to observations.
- ``step(n)``: query payload JSON ``{"v", "action": int, "client"}``; reply payload = the next
  observation's bytes, followed by the terminal observation's bytes when the episode ended (the
  worker auto-resets, as SB3's SubprocVecEnv does); attachment JSON ``{"v", "reward",
  "terminated", "truncated", "info", "reset_info"}`` (``reset_info`` only when it ended).
- A worker announces itself with the liveliness token ``alive(n)``; errors come back as
  ``reply_err`` with a UTF-8 message ``"<ExceptionType>: <text>"``.

Anything malformed (not JSON, not an object, a missing or mistyped field, another protocol
version, an observation of the wrong size) raises :class:`ProtocolError` at once, with what was
wrong: a bad message is an error, never something to wait on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PROTOCOL_V = 1


class ProtocolError(ValueError):
    """A training-protocol message that does not follow the protocol (says what was wrong)."""


# ------------------------------------------------------------------ helpers


def jsonable(x: Any) -> Any:
    """Info values as plain JSON (numpy arrays and scalars become lists and numbers)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float | int | str | bool) or x is None:
        return x
    return repr(x)


def _dumps(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj).encode()


def _object(raw: bytes | None, what: str, empty_ok: bool = False) -> dict[str, Any]:
    """A JSON object from ``raw``; an empty payload is ``{}`` only where ``empty_ok``."""
    if not raw:
        if empty_ok:
            return {}
        raise ProtocolError(f"{what}: empty, expected a JSON object")
    try:
        out = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as e:
        raise ProtocolError(f"{what}: not JSON ({e})") from None
    if not isinstance(out, dict):
        raise ProtocolError(f"{what}: expected a JSON object, got {type(out).__name__}")
    return out


def _check_version(d: dict[str, Any], what: str, required: bool) -> None:
    if "v" not in d:
        if required:
            raise ProtocolError(f"{what}: no protocol version 'v'")
        return
    v = d["v"]
    if isinstance(v, bool) or not isinstance(v, int) or v != PROTOCOL_V:
        raise ProtocolError(f"{what}: peer speaks protocol v{v!r}, this side v{PROTOCOL_V}")


def _int(d: dict[str, Any], name: str, what: str, optional: bool = False) -> int | None:
    v = d.get(name)
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"{what}: {name!r} must be an integer, got {v!r}")
    return v


def _bool(d: dict[str, Any], name: str, what: str) -> bool:
    v = d.get(name)
    if not isinstance(v, bool):
        raise ProtocolError(f"{what}: {name!r} must be true or false, got {v!r}")
    return v


def _dict(d: dict[str, Any], name: str, what: str) -> dict[str, Any]:
    v = d.get(name)
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise ProtocolError(f"{what}: {name!r} must be a JSON object, got {type(v).__name__}")
    return v


# ------------------------------------------------------------------ observations


@dataclass(frozen=True)
class SpaceDesc:
    """A Box observation space as it travels: ``low``/``high`` a number (uniform) or an array."""

    shape: tuple[int, ...]
    dtype: str
    low: float | int | np.ndarray
    high: float | int | np.ndarray

    @classmethod
    def of(cls, shape: tuple[int, ...], dtype: Any, low: Any, high: Any) -> SpaceDesc:
        lo, hi = np.asarray(low), np.asarray(high)
        # A uniform bound travels as one number (a 128x128 list would be 16 k numbers).
        return cls(
            shape=tuple(int(s) for s in shape),
            dtype=str(np.dtype(dtype)),
            low=lo.flat[0].item() if np.all(lo == lo.flat[0]) else lo,
            high=hi.flat[0].item() if np.all(hi == hi.flat[0]) else hi,
        )

    def to_json(self) -> dict[str, Any]:
        def bound(b: float | int | np.ndarray) -> Any:
            return b.tolist() if isinstance(b, np.ndarray) else b

        return {
            "shape": list(self.shape),
            "dtype": self.dtype,
            "low": bound(self.low),
            "high": bound(self.high),
        }

    @classmethod
    def from_json(cls, d: Any) -> SpaceDesc:
        what = "observation_space"
        if not isinstance(d, dict):
            raise ProtocolError(f"{what}: expected a JSON object, got {type(d).__name__}")
        shape = d.get("shape")
        if not isinstance(shape, list) or not all(isinstance(s, int) and s > 0 for s in shape):
            raise ProtocolError(f"{what}: 'shape' must be a list of positive integers, got {shape!r}")
        try:
            dtype = np.dtype(d.get("dtype"))
        except TypeError as e:
            raise ProtocolError(f"{what}: bad 'dtype' {d.get('dtype')!r} ({e})") from None
        bounds: list[float | int | np.ndarray] = []
        for name in ("low", "high"):
            b = d.get(name)
            if isinstance(b, list):
                try:
                    arr = np.asarray(b, dtype=dtype).reshape(shape)
                except (ValueError, TypeError) as e:
                    raise ProtocolError(f"{what}: {name!r} does not fit shape {shape} ({e})") from None
                bounds.append(arr)
            elif isinstance(b, int | float) and not isinstance(b, bool):
                bounds.append(b)
            else:
                raise ProtocolError(f"{what}: {name!r} must be a number or a list, got {b!r}")
        return cls(shape=tuple(shape), dtype=str(dtype), low=bounds[0], high=bounds[1])


class ObsCodec:
    """Observations as raw C-order bytes of one fixed shape and dtype."""

    def __init__(self, shape: tuple[int, ...], dtype: Any) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.nbytes = int(np.prod(self.shape)) * self.dtype.itemsize

    def encode(self, obs: Any) -> bytes:
        arr = np.ascontiguousarray(obs, dtype=self.dtype)
        if arr.shape != self.shape:
            raise ValueError(f"env returned observation of shape {arr.shape}, space says {self.shape}")
        return arr.tobytes()

    def decode(self, payload: bytes, count: int = 1) -> list[np.ndarray]:
        """``count`` observations back to back; the payload must hold exactly that many."""
        if len(payload) != count * self.nbytes:
            raise ProtocolError(
                f"observation payload of {len(payload)} bytes, expected {count} x {self.nbytes}"
            )
        return [
            np.frombuffer(
                payload, dtype=self.dtype, count=self.nbytes // self.dtype.itemsize, offset=i * self.nbytes
            )
            .reshape(self.shape)
            .copy()
            for i in range(count)
        ]


class FrameCodec:
    """Camera frames (JPEG bytes) as they travel: each one prefixed with its length (4 bytes, big-endian).

    Same interface as :class:`ObsCodec`, so two frames (a terminal and a new first one) concatenate
    like two observations do.
    """

    #: No camera frame is bigger (a 4096x4096 JPEG at quality 100 is about 10 MB).
    MAX_FRAME_BYTES = 16 * 2**20

    def encode(self, frame: bytes) -> bytes:
        if not 0 < len(frame) <= self.MAX_FRAME_BYTES:
            raise ValueError(f"a frame of {len(frame)} bytes (1..{self.MAX_FRAME_BYTES})")
        return len(frame).to_bytes(4, "big") + frame

    def decode(self, payload: bytes, count: int = 1) -> list[bytes]:
        """``count`` frames back to back; the payload must hold exactly that many."""
        out: list[bytes] = []
        at = 0
        for i in range(count):
            if len(payload) < at + 4:
                raise ProtocolError(
                    f"frame payload of {len(payload)} bytes ends before frame {i + 1} of {count}"
                )
            n = int.from_bytes(payload[at : at + 4], "big")
            if not 0 < n <= self.MAX_FRAME_BYTES or len(payload) < at + 4 + n:
                raise ProtocolError(
                    f"frame {i + 1} of {count}: length {n} does not fit the {len(payload)}-byte payload"
                )
            out.append(bytes(payload[at + 4 : at + 4 + n]))
            at += 4 + n
        if at != len(payload):
            raise ProtocolError(f"frame payload has {len(payload) - at} bytes after its {count} frame(s)")
        return out


@dataclass(frozen=True)
class FrameRequest:
    """What a trainer asks a worker to ship instead of observations: frames of this size and JPEG quality."""

    width: int
    height: int
    jpeg_quality: int

    def __post_init__(self) -> None:
        if not (0 < self.width <= 4096 and 0 < self.height <= 4096):
            raise ProtocolError(f"frames: size {self.width}x{self.height} outside 1..4096")
        if not 1 <= self.jpeg_quality <= 100:
            raise ProtocolError(f"frames: jpeg_quality {self.jpeg_quality} outside 1..100")

    def to_json(self) -> dict[str, int]:
        return {"width": self.width, "height": self.height, "jpeg_quality": self.jpeg_quality}

    @classmethod
    def from_json(cls, d: Any, what: str) -> FrameRequest:
        if not isinstance(d, dict):
            raise ProtocolError(f"{what}: 'frames' must be a JSON object, got {type(d).__name__}")
        vals = [_int(d, k, f"{what} frames") for k in ("width", "height", "jpeg_quality")]
        return cls(*(int(v) for v in vals if v is not None))


# ------------------------------------------------------------------ requests (trainer -> worker)


@dataclass(frozen=True)
class ResetRequest:
    seed: int | None
    options: dict[str, Any]
    client: str | None
    #: Ship camera frames from this reset on (None: observations).
    frames: FrameRequest | None = None


@dataclass(frozen=True)
class StepRequest:
    action: int
    client: str | None


def encode_info_request() -> bytes:
    return _dumps({"v": PROTOCOL_V})


def encode_reset_request(
    seed: int | None, options: dict[str, Any] | None, client: str, frames: FrameRequest | None = None
) -> bytes:
    body: dict[str, Any] = {"v": PROTOCOL_V, "seed": seed, "options": options or {}, "client": client}
    if frames is not None:
        body["frames"] = frames.to_json()
    return _dumps(body)


def encode_step_request(action: int, client: str) -> bytes:
    return _dumps({"v": PROTOCOL_V, "action": int(action), "client": client})


def _client(d: dict[str, Any], what: str) -> str | None:
    c = d.get("client")
    if c is not None and not isinstance(c, str):
        raise ProtocolError(f"{what}: 'client' must be a string, got {c!r}")
    return c


def decode_info_request(raw: bytes | None) -> None:
    # An empty query is allowed (a person asking with `z_get`); a wrong version is not.
    _check_version(_object(raw, "info request", empty_ok=True), "info request", required=False)


def decode_reset_request(raw: bytes | None) -> ResetRequest:
    what = "reset request"
    d = _object(raw, what, empty_ok=True)
    _check_version(d, what, required=False)
    frames = d.get("frames")
    return ResetRequest(
        seed=_int(d, "seed", what, optional=True),
        options=_dict(d, "options", what),
        client=_client(d, what),
        frames=None if frames is None else FrameRequest.from_json(frames, what),
    )


def decode_step_request(raw: bytes | None) -> StepRequest:
    what = "step request"
    d = _object(raw, what)
    _check_version(d, what, required=False)
    action = _int(d, "action", what)
    assert action is not None
    return StepRequest(action=action, client=_client(d, what))


# ------------------------------------------------------------------ replies (worker -> trainer)


@dataclass(frozen=True)
class InfoReply:
    env_id: str
    env_kwargs: dict[str, Any]
    observation_space: SpaceDesc
    n_actions: int
    #: Everything else the worker said (pid, host, client, steps, ...), for logs.
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class StepReply:
    obs: Any
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    #: The episode's last observation when it ended (``obs`` is then the next episode's first).
    terminal_obs: Any = None
    reset_info: dict[str, Any] = field(default_factory=dict)


def encode_info_reply(env_desc: dict[str, Any], space: SpaceDesc, n_actions: int, **extra: Any) -> bytes:
    """``env_desc`` holds ``env_id`` and ``env_kwargs``; ``extra`` pid, host, client, steps."""
    return _dumps(
        {
            "v": PROTOCOL_V,
            **env_desc,
            "observation_space": space.to_json(),
            "n_actions": int(n_actions),
            **extra,
        }
    )


def decode_info_reply(raw: bytes | None) -> tuple[InfoReply, dict[str, Any]]:
    """The parsed reply and the raw JSON object (kept whole as the trainer's ``remote_info``)."""
    what = "info reply"
    d = _object(raw, what)
    _check_version(d, what, required=True)
    if "observation_space" not in d:
        raise ProtocolError(f"{what}: no 'observation_space'")
    n_actions = _int(d, "n_actions", what)
    assert n_actions is not None
    if n_actions <= 0:
        raise ProtocolError(f"{what}: 'n_actions' must be positive, got {n_actions}")
    env_id = d.get("env_id")
    known = {"v", "env_id", "env_kwargs", "observation_space", "n_actions"}
    reply = InfoReply(
        env_id=str(env_id) if env_id is not None else "",
        env_kwargs=_dict(d, "env_kwargs", what),
        observation_space=SpaceDesc.from_json(d["observation_space"]),
        n_actions=n_actions,
        extra={k: v for k, v in d.items() if k not in known},
    )
    return reply, d


Codec = ObsCodec | FrameCodec


def _check_frames(att: dict[str, Any], codec: Codec, what: str) -> None:
    """The reply carries what the codec expects: frames for a FrameCodec, observations otherwise."""
    ships = att.get("frames", False) is True
    if ships != isinstance(codec, FrameCodec):
        raise ProtocolError(
            f"{what}: the worker shipped {'frames' if ships else 'observations'}, this side expects "
            f"{'frames' if isinstance(codec, FrameCodec) else 'observations'} (a worker of an older "
            "mavnav ships no frames)"
        )


def encode_reset_reply(codec: Codec, obs: Any, info: dict[str, Any]) -> tuple[bytes, bytes]:
    """(payload, attachment) of a reset reply (``obs``: an array, or a JPEG for a FrameCodec)."""
    att = {"v": PROTOCOL_V, "info": jsonable(info), "frames": isinstance(codec, FrameCodec)}
    return codec.encode(obs), _dumps(att)


def decode_reset_reply(codec: Codec, payload: bytes, attachment: bytes | None) -> tuple[Any, dict[str, Any]]:
    what = "reset reply"
    att = _object(attachment, f"{what} attachment")
    _check_version(att, what, required=True)
    _check_frames(att, codec, what)
    info = dict(_dict(att, "info", what))
    (obs,) = codec.decode(payload, 1)
    return obs, info


def encode_step_reply(
    codec: Codec,
    obs: Any,
    reward: float,
    terminated: bool,
    truncated: bool,
    info: dict[str, Any],
    new_obs: Any = None,
    reset_info: dict[str, Any] | None = None,
) -> tuple[bytes, bytes]:
    """(payload, attachment) of a step reply; ``new_obs``/``reset_info`` after an auto-reset."""
    att: dict[str, Any] = {
        "v": PROTOCOL_V,
        "reward": float(reward),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "info": jsonable(info),
        "frames": isinstance(codec, FrameCodec),
    }
    payload = codec.encode(obs)
    if new_obs is not None:
        payload = codec.encode(new_obs) + payload
        att["reset_info"] = jsonable(reset_info or {})
    return payload, _dumps(att)


def decode_step_reply(codec: Codec, payload: bytes, attachment: bytes | None) -> StepReply:
    """The reply; with a FrameCodec its ``obs`` and ``terminal_obs`` are JPEG bytes."""
    what = "step reply"
    att = _object(attachment, f"{what} attachment")
    _check_version(att, what, required=True)
    _check_frames(att, codec, what)
    reward = att.get("reward")
    if isinstance(reward, bool) or not isinstance(reward, int | float):
        raise ProtocolError(f"{what}: 'reward' must be a number, got {reward!r}")
    terminated = _bool(att, "terminated", what)
    truncated = _bool(att, "truncated", what)
    info = dict(_dict(att, "info", what))
    if terminated or truncated:
        obs, terminal = codec.decode(payload, 2)
        return StepReply(
            obs, float(reward), terminated, truncated, info, terminal, dict(_dict(att, "reset_info", what))
        )
    (obs,) = codec.decode(payload, 1)
    return StepReply(obs, float(reward), terminated, truncated, info)
