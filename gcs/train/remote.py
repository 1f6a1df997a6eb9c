"""Remote training envs: ``python -m sim worker --pool NAME`` processes reached over Zenoh.

The wire protocol (requests, replies, version) lives in ``shared/trainproto.py``, which the
worker side (``sim/worker.py``) uses too; a malformed reply raises :class:`WorkerError` at once.

With ``frames`` (the trainer's ``estimator``), the workers ship camera JPEGs instead of views
and :class:`ZenohVecEnv` turns each into the policy's view with ``to_view`` (the pilot's frame ->
view path with the trainer's depth estimator): the workers need no estimator, and the trainer's
device (a GPU) runs it.

A worker that stops answering (killed, hung, network gone) is noticed by the query timeout or
by its liveliness token going away, whichever comes first; its env is replaced by a spare worker
of the pool (the episode in flight ends as truncated) or, with no spare, :class:`WorkerLostError` is
raised with a message saying what to do. Nothing here waits without a deadline.
"""

from __future__ import annotations

import logging
import os
import socket
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import zenoh
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn

from shared import trainproto as tp
from shared.keys import TrainKeys
from shared.transport import Presence

log = logging.getLogger(__name__)

PROTOCOL_V = tp.PROTOCOL_V
#: The depth view's shape (channels, height, width): what estimated frames become.
VIEW_SHAPE = (1, 128, 128)
_NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE
_T = TypeVar("_T")


class WorkerLostError(RuntimeError):
    """A remote worker stopped answering and no spare worker of the pool could take its place."""


class WorkerError(RuntimeError):
    """A worker answered with an error (a bug or a bad request: not retried)."""


class _NoReplyError(Exception):
    pass


def space_from_info(desc: dict[str, Any] | tp.SpaceDesc) -> gym.spaces.Box:
    """The Box a worker's ``observation_space`` description stands for."""
    d = desc if isinstance(desc, tp.SpaceDesc) else tp.SpaceDesc.from_json(desc)
    return gym.spaces.Box(low=d.low, high=d.high, shape=d.shape, dtype=np.dtype(d.dtype))


def _first_reply(handler: Any, what: str) -> tuple[bytes, bytes | None]:
    """The first reply of a query: (payload, raw attachment); raises _NoReplyError or WorkerError."""
    for reply in handler:
        if reply.ok is not None:
            s = reply.ok
            return s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else None
        err = reply.err
        msg = err.payload.to_bytes().decode(errors="replace") if err is not None else "unknown error"
        if msg.startswith("timeout") or "Timeout" in msg:
            raise _NoReplyError(msg)
        raise WorkerError(f"{what}: worker replied with an error: {msg}")
    raise _NoReplyError(f"{what}: no reply")


class ZenohVecEnv(VecEnv):
    """An SB3 VecEnv whose envs are remote workers of one pool (one env per worker).

    Workers are discovered by liveliness; once no new token has arrived for ``settle_s``, the
    ``n`` lowest-numbered alive ones are used and the rest are spares. Steps go out to all
    workers at once (``step_async``) and are collected with a deadline (``step_wait``), so a
    slow or dead worker costs at most ``timeout_s``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        pool: str,
        n: int,
        timeout_s: float = 10.0,
        discover_timeout_s: float = 60.0,
        client_id: str | None = None,
        settle_s: float = 0.5,
        frames: tp.FrameRequest | None = None,
        to_view: Callable[[bytes], np.ndarray] | None = None,
    ) -> None:
        if (frames is None) != (to_view is None):
            raise ValueError("frames and to_view go together: frames are shipped to be made into views")
        self.frames = frames
        self._to_view = to_view
        self.session = session
        self.keys = TrainKeys(pool)
        self.pool = pool
        self.timeout_s = float(timeout_s)
        self.client_id = client_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        deadline = time.monotonic() + discover_timeout_s
        self.presence = Presence(session, self.keys.alive_any())
        if not self.presence.wait_for(lambda s: len(s) >= n, discover_timeout_s):
            have = len(self.presence.alive())
            self.presence.close()
            raise WorkerLostError(
                f"only {have} of {n} remote workers of pool {pool!r} appeared within "
                f"{discover_timeout_s:.0f} s: start more with `python -m sim worker --pool {pool}` "
                "(same Zenoh endpoints) or ask for fewer"
            )
        alive = self._settled(settle_s, deadline)
        self.workers: list[int] = alive[:n]
        self.dead: set[int] = set()
        self.replaced = 0
        info_key = self.keys.info(self.workers[0])
        try:
            payload, _ = self._query(info_key, tp.encode_info_request(), "info")
            info, desc = self._decode(tp.decode_info_reply, f"info {info_key}", payload)
        except _NoReplyError as e:
            self.presence.close()
            raise WorkerLostError(
                f"remote worker {self.workers[0]} of pool {pool!r} did not answer: {e}"
            ) from e
        except WorkerError:
            self.presence.close()
            raise
        self.remote_info = desc
        obs_space = space_from_info(info.observation_space)
        if frames is not None:
            problem = (
                "ships no camera frames (a worker of an older mavnav): update it"
                if desc.get("ships_frames") is not True
                else None
                if obs_space.shape == VIEW_SHAPE and obs_space.dtype == np.uint8
                else f"observes {obs_space.shape} {obs_space.dtype}, not the (1, 128, 128) uint8 depth view"
            )
            if problem is not None:
                self.presence.close()
                raise WorkerError(
                    f"remote worker {self.workers[0]} of pool {pool!r} {problem}; "
                    "training with an estimator needs its frames"
                )
        act_space = gym.spaces.Discrete(info.n_actions)
        super().__init__(n, obs_space, act_space)
        self._codec: tp.ObsCodec | tp.FrameCodec = (
            tp.ObsCodec(tuple(obs_space.shape), obs_space.dtype) if frames is None else tp.FrameCodec()
        )
        self._pending: list[Any] = [None] * n
        self._last_obs: list[np.ndarray | None] = [None] * n
        self._actions: np.ndarray | None = None
        self._base_seed: int | None = None
        log.info("remote workers of pool %r: using %s (spares: %s)", pool, self.workers, alive[n:])

    # -- plumbing -------------------------------------------------------------------------------
    def _settled(self, settle_s: float, deadline: float) -> list[int]:
        """The alive workers once no new token has arrived for ``settle_s`` (or at ``deadline``).

        Just after connecting, tokens arrive one by one and a liveliness query can answer with
        only those this session has heard of so far (seen: workers 1 and 2 of 0, 1, 2), so
        "the lowest n" would depend on arrival order; a short quiet period makes it not.
        """
        seen = {self.keys.worker_of(k) for k in self.presence.alive()} | self._snapshot()
        while time.monotonic() < deadline:
            now = seen

            def changed(s: set[str], now: set[int] = now) -> bool:
                return not {self.keys.worker_of(k) for k in s} <= now

            if not self.presence.wait_for(changed, min(settle_s, max(0.0, deadline - time.monotonic()))):
                break
            seen = now | {self.keys.worker_of(k) for k in self.presence.alive()}
        return sorted(seen)

    def _snapshot(self) -> set[int]:
        out: set[int] = set()
        for reply in self.session.liveliness().get(self.keys.alive_any(), timeout=min(self.timeout_s, 5.0)):
            if reply.ok is not None:
                out.add(self.keys.worker_of(str(reply.ok.key_expr)))
        return out

    def _get(self, key: str, body: bytes) -> Any:
        # No consolidation: a reply is delivered as it arrives, not held until the query ends.
        return self.session.get(key, payload=body, timeout=self.timeout_s, consolidation=_NO_CONSOLIDATION)

    def _query(self, key: str, body: bytes, what: str) -> tuple[bytes, bytes | None]:
        return _first_reply(self._get(key, body), f"{what} {key}")

    @staticmethod
    def _decode(fn: Callable[..., _T], what: str, *args: Any) -> _T:
        """A reply decoded by ``fn``; a malformed one is a WorkerError (a bug: not retried)."""
        try:
            return fn(*args)
        except tp.ProtocolError as e:
            raise WorkerError(f"{what}: malformed reply: {e}") from e

    def _obs(self, shipped: Any) -> np.ndarray:
        """What a worker shipped as the observation SB3 gets: the view itself, or a frame's view."""
        if self._to_view is None:
            return np.asarray(shipped)
        return self._to_view(shipped)[None]

    def _reset_body(self, seed: int | None, options: dict[str, Any] | None) -> bytes:
        return tp.encode_reset_request(seed, options, self.client_id, self.frames)

    def _reset_one(
        self, i: int, seed: int | None, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        key = self.keys.reset(self.workers[i])
        payload, att = self._query(key, self._reset_body(seed, options), "reset")
        shipped, info = self._decode(tp.decode_reset_reply, f"reset {key}", self._codec, payload, att)
        obs = self._obs(shipped)
        self._last_obs[i] = obs
        return obs, info

    def _spare(self) -> int | None:
        in_use = set(self.workers)
        alive = sorted(self.keys.worker_of(k) for k in self.presence.alive())
        for w in alive:
            if w not in in_use and w not in self.dead:
                return w
        return None

    def _replace(self, i: int, reason: str) -> tuple[np.ndarray, dict[str, Any]]:
        """Swap env ``i``'s lost worker for a spare; returns the spare's first observation."""
        lost = self.workers[i]
        self.dead.add(lost)
        while True:
            spare = self._spare()
            if spare is None:
                raise WorkerLostError(
                    f"remote worker {lost} of pool {self.pool!r} was lost ({reason}) and no spare worker "
                    f"is alive: start another `python -m sim worker --pool {self.pool}` "
                    "and resume with --resume"
                )
            log.warning("remote worker %d lost (%s): replacing it with spare worker %d", lost, reason, spare)
            self.workers[i] = spare
            self.replaced += 1
            seed = None if self._base_seed is None else self._base_seed + 10_000 + self.replaced
            try:
                return self._reset_one(i, seed, None)
            except _NoReplyError as e:
                self.dead.add(spare)
                reason = f"spare {spare} did not answer either: {e}"

    # -- VecEnv ---------------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        if self._seeds[0] is not None:
            self._base_seed = self._seeds[0]
        handles = []
        for i, w in enumerate(self.workers):
            handles.append(self._get(self.keys.reset(w), self._reset_body(self._seeds[i], self._options[i])))
        obs = []
        for i, h in enumerate(handles):
            what = f"reset {self.keys.reset(self.workers[i])}"
            try:
                payload, att = _first_reply(h, what)
                shipped, self.reset_infos[i] = self._decode(
                    tp.decode_reset_reply, what, self._codec, payload, att
                )
                o = self._obs(shipped)
                self._last_obs[i] = o
            except _NoReplyError as e:
                o, self.reset_infos[i] = self._replace(i, str(e))
            obs.append(o)
        self._reset_seeds()
        self._reset_options()
        return np.stack(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)
        for i, w in enumerate(self.workers):
            if not self.presence.is_alive(self.keys.alive(w)):
                self._pending[i] = None  # liveliness already gone: do not wait for a timeout
                continue
            body = tp.encode_step_request(int(self._actions[i]), self.client_id)
            self._pending[i] = self._get(self.keys.step(w), body)

    def step_wait(self) -> VecEnvStepReturn:
        obs = []
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = []
        for i in range(self.num_envs):
            h = self._pending[i]
            self._pending[i] = None
            what = f"step {self.keys.step(self.workers[i])}"
            try:
                if h is None:
                    raise _NoReplyError("its liveliness token is gone")
                payload, att = _first_reply(h, what)
            except _NoReplyError as e:
                last = self._last_obs[i]
                o, _ = self._replace(i, str(e))
                # The episode in flight is cut short: truncated, bootstrapped from its last observation.
                info = {"TimeLimit.truncated": True, "terminal_observation": last, "worker_lost": True}
                obs.append(o)
                dones[i] = True
                infos.append(info)
                continue
            r = self._decode(tp.decode_step_reply, what, self._codec, payload, att)
            info = r.info
            if r.terminal_obs is not None:
                info["terminal_observation"] = self._obs(r.terminal_obs)
                info["TimeLimit.truncated"] = r.truncated and not r.terminated
                self.reset_infos[i] = r.reset_info
            o = self._obs(r.obs)
            self._last_obs[i] = o
            rewards[i] = r.reward
            dones[i] = r.terminated or r.truncated
            obs.append(o)
            infos.append(info)
        return np.stack(obs), rewards, dones, infos

    def close(self) -> None:
        self.presence.close()

    # Remote envs have no local attributes to reach: the few SB3 calls that ask get None/False.
    #: The env attributes a remote worker's answer is known without asking it (a gymnasium env's
    #: ``render_mode`` is None: workers never render for a person).
    KNOWN_ATTRS: ClassVar[dict[str, Any]] = {"render_mode": None}

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        # Never a silent None for an attribute the remote env may well have: say it cannot be read.
        if attr_name not in self.KNOWN_ATTRS:
            raise AttributeError(
                f"remote training envs do not serve attribute {attr_name!r} over Zenoh "
                f"(known here: {sorted(self.KNOWN_ATTRS)}); read it from a local env"
            )
        return [self.KNOWN_ATTRS[attr_name] for _ in self._idx(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(f"remote training envs cannot set {attr_name!r} over Zenoh")

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"remote training envs cannot call {method_name!r} over Zenoh")

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper[Any, Any, Any, Any]], indices: Any = None
    ) -> list[bool]:
        return [False for _ in self._idx(indices)]

    def _idx(self, indices: Any) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)


def wait_for_workers(session: zenoh.Session, pool: str, n: int, timeout_s: float) -> list[int]:
    """Indices of alive workers of ``pool`` once at least ``n`` are up (tests, bench); raises on timeout."""
    keys = TrainKeys(pool)
    pres = Presence(session, keys.alive_any())
    try:
        if not pres.wait_for(lambda s: len(s) >= n, timeout_s):
            raise WorkerLostError(
                f"only {len(pres.alive())} of {n} workers of pool {pool!r} after {timeout_s:.0f} s"
            )
        return sorted(keys.worker_of(k) for k in pres.alive())
    finally:
        pres.close()
