"""``python -m sim worker --pool NAME``: one simulator env served to a remote trainer over Zenoh.

Serves ``reset``, ``step`` and ``info`` queryables on ``TrainKeys(pool)`` for worker number ``n``
and holds the liveliness token ``TrainKeys(pool).alive(n)`` while it serves. Observations travel
as raw uint8 bytes, or, when the trainer's reset asks for frames, as the camera JPEG of the
same pose (the trainer applies its depth estimator); the episode auto-resets like SB3's
SubprocVecEnv (the terminal observation follows the new one in the same reply). The protocol
(encoding, version) is ``shared/trainproto.py``, shared with the trainer side
(``gcs/train/remote.py``).

Queries are handed from Zenoh's callback threads to the main thread through a queue, so the env
is only ever touched by one thread and Ctrl-C / SIGTERM stop the worker cleanly.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import secrets
import socket
import sys
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym
import zenoh

from shared import trainproto as tp
from shared.camera import encode_jpeg
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args
from shared.keys import TrainKeys
from shared.lifecycle import stop_on_signals
from shared.logs import setup_logging
from shared.sim_env import ENV_ID, extras
from shared.transport import ZenohOptions, add_zenoh_args, open_session

log = logging.getLogger(__name__)

PROTOCOL_V = tp.PROTOCOL_V
#: Kept here for callers of the worker module; the one definition is ``shared.trainproto``.
jsonable = tp.jsonable
DEFAULT_ENV_ID = ENV_ID


#: Env kwargs that have a flag of their own (``WorkerConfig`` fields of the same name).
ENV_KWARG_FLAGS = ("arena", "density", "obs", "mode", "max_steps", "cap_m")


@dataclass(frozen=True)
class WorkerConfig:
    """``python -m sim worker``: the worker's options (the Zenoh flags are ``shared.transport``'s).

    ``arena`` .. ``cap_m`` are env kwargs: unset, the env's own default holds."""

    #: Worker pool name (train/<pool>/... keys).
    pool: str = "default"
    #: Worker number in the pool.
    index: int | None = field(
        default=None,
        metadata={"help_default": "a random number from 1000 up, so replicas started at once never collide"},
    )
    #: Gymnasium env id.
    env_id: str = DEFAULT_ENV_ID
    #: Arena name, or an arena JSON file (env kwarg).
    arena: str | None = field(default=None, metadata={"help_default": "the env's"})
    #: Obstacle density (env kwarg).
    density: str | None = field(default=None, metadata={"help_default": "the env's"})
    #: Observation kind (env kwarg).
    obs: Literal["depth", "rgb"] | None = field(default=None, metadata={"help_default": "the env's"})
    #: Motion mode (env kwarg).
    mode: Literal["step", "rc"] | None = field(default=None, metadata={"help_default": "the env's"})
    #: Episode step limit (env kwarg).
    max_steps: int | None = field(default=None, metadata={"help_default": "the env's"})
    #: Distance cap per episode, m (env kwarg).
    cap_m: float | None = field(default=None, metadata={"help_default": "the env's"})
    #: Extra env kwargs as a JSON object (the flags above win over its keys).
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # A pool name that cannot be a key (``--pool 'a/b'``): one line now, before the env is built.
        TrainKeys(self.pool)
        if self.index is not None and self.index < 0:
            raise ValueError(f"--index {self.index}: must be >= 0")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> WorkerConfig:
        """The config of parsed flags (a ``ValueError`` line for a value the worker refuses)."""
        return dataclass_from_args(cls, args)

    def make_kwargs(self) -> dict[str, Any]:
        """The env's kwargs: ``env_kwargs`` with every env-kwarg flag that was given on top."""
        kw = dict(self.env_kwargs)
        for name in ENV_KWARG_FLAGS:
            v = getattr(self, name)
            if v is not None:
                kw[name] = v
        return kw


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``WorkerConfig``'s flags and the Zenoh flags (the dispatcher adds -v)."""
    add_dataclass_args(parser, WorkerConfig, fill_defaults=True)
    add_zenoh_args(parser)


class Worker:
    """One env behind three queryables. ``serve()`` runs until ``stop()`` or ``stop_event`` is set."""

    def __init__(
        self,
        session: zenoh.Session,
        pool: str,
        index: int,
        env: gym.Env[Any, Any],
        env_desc: dict[str, Any],
        stop_event: threading.Event | None = None,
    ):
        self.session = session
        self.keys = TrainKeys(pool)
        self.index = index
        self.env = env
        self.env_desc = env_desc
        self.client: str | None = None
        self.needs_reset = True
        self.steps = 0
        self._q: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue()
        self._stop = stop_event if stop_event is not None else threading.Event()
        obs_space = env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or not isinstance(env.action_space, gym.spaces.Discrete):
            raise TypeError("a training worker serves a Box observation and a Discrete action space")
        self.obs_space = obs_space
        self.n_actions = int(env.action_space.n)
        self.codec = tp.ObsCodec(tuple(obs_space.shape), obs_space.dtype)
        self.frame_codec = tp.FrameCodec()
        #: What the trainer's last reset asked for instead of observations (None: observations).
        self.frames: tp.FrameRequest | None = None
        self.space_desc = tp.SpaceDesc.of(obs_space.shape, obs_space.dtype, obs_space.low, obs_space.high)
        self._qs = [
            session.declare_queryable(self.keys.reset(index), lambda q: self._q.put(("reset", q))),
            session.declare_queryable(self.keys.step(index), lambda q: self._q.put(("step", q))),
            session.declare_queryable(self.keys.info(index), lambda q: self._q.put(("info", q))),
        ]
        # Liveliness last: a trainer that sees the token finds the queryables already there.
        self._token = session.liveliness().declare_token(self.keys.alive(index))
        log.info("worker %d of pool %r serving %s", index, pool, env_desc.get("env_id"))

    def stop(self) -> None:
        """Stop serving (from another thread; a signal handler only sets ``stop_event``)."""
        self._stop.set()
        self._q.put(None)

    def close(self) -> None:
        self._token.undeclare()
        for q in self._qs:
            q.undeclare()
        self.env.close()

    @staticmethod
    def _raw(query: zenoh.Query) -> bytes | None:
        return None if query.payload is None else query.payload.to_bytes()

    def handle(self, kind: str, query: zenoh.Query) -> None:
        try:
            if kind == "info":
                tp.decode_info_request(self._raw(query))
                desc = tp.encode_info_reply(
                    self.env_desc,
                    self.space_desc,
                    self.n_actions,
                    pid=os.getpid(),
                    host=socket.gethostname(),
                    client=self.client,
                    steps=self.steps,
                    ships_frames=True,
                )
                query.reply(query.key_expr, desc)
            elif kind == "reset":
                req = tp.decode_reset_request(self._raw(query))
                if req.client != self.client:
                    log.info("worker %d: now serving trainer %s", self.index, req.client)
                    self.client = req.client
                obs, info = self.env.reset(seed=req.seed, options=req.options or None)
                self.needs_reset = False
                self.frames = req.frames
                payload, att = tp.encode_reset_reply(self._codec(), self._ship(obs), info)
                query.reply(query.key_expr, payload, attachment=att)
            elif kind == "step":
                step = tp.decode_step_request(self._raw(query))
                if self.needs_reset:
                    raise RuntimeError("step before reset")
                obs, reward, terminated, truncated, info = self.env.step(step.action)
                self.steps += 1
                # The frame of the terminal pose is rendered before the auto-reset moves the vehicle.
                obs = self._ship(obs)
                new_obs, reset_info = None, None
                if terminated or truncated:
                    first, reset_info = self.env.reset()
                    new_obs = self._ship(first)
                payload, att = tp.encode_step_reply(
                    self._codec(),
                    obs,
                    float(reward),
                    bool(terminated),
                    bool(truncated),
                    info,
                    new_obs,
                    reset_info,
                )
                query.reply(query.key_expr, payload, attachment=att)
        except Exception as e:
            log.warning("worker %d: %s query failed: %s", self.index, kind, e)
            query.reply_err(f"{type(e).__name__}: {e}".encode())

    def _codec(self) -> tp.ObsCodec | tp.FrameCodec:
        return self.codec if self.frames is None else self.frame_codec

    def _ship(self, obs: Any) -> Any:
        """The observation, or (frames asked for) the camera JPEG rendered at the env's pose now."""
        f = self.frames
        if f is None:
            return obs
        rgb, _ = extras(self.env).render_rgbd(f.width, f.height)
        return encode_jpeg(rgb, f.jpeg_quality)

    def serve(self) -> None:
        # The 0.5 s poll is what a signal's stop_event.set() waits for at most.
        while not self._stop.is_set():
            try:
                item = self._q.get(timeout=0.5)
            except queue.Empty:
                continue
            if item is None:
                break
            kind, query = item
            item = None
            try:
                self.handle(kind, query)
            finally:
                # Finalise now: the trainer's get() completes at once instead of at its timeout.
                query.drop()


def pick_index() -> int:
    """A random worker number, so workers started at the same instant (compose replicas) never
    collide: "lowest free number" would race. The trainer uses the lowest-numbered alive workers
    and keeps the rest as spares, so any numbers work."""
    return 1000 + secrets.randbelow(2**31 - 1001)


def _settings(env: gym.Env[Any, Any]) -> dict[str, Any]:
    """``{"policy_settings": ...}`` when the env declares them (the trainer stamps its contract from it)."""
    fn = getattr(env.unwrapped, "policy_settings", None)
    return {"policy_settings": fn().to_dict()} if callable(fn) else {}


def run(cfg: WorkerConfig, args: argparse.Namespace) -> int:
    """Serve one env of ``cfg`` on the Zenoh session of ``args`` (``add_zenoh_args``'s flags)."""
    # Handlers first, before the env is built and long before the liveliness token says "here":
    # a SIGTERM at any point after this (a trainer or compose stopping a worker it just saw)
    # exits cleanly with 0, never -15. The handler only sets the event, which the serve loop
    # polls (taking the queue's lock inside a handler could deadlock against the main thread).
    stop = stop_on_signals("worker stopping")
    kwargs = cfg.make_kwargs()
    log.info("worker: building env %s", cfg.env_id)
    env = gym.make(cfg.env_id, **kwargs)
    if stop.is_set():
        env.close()
        return 0
    with open_session(ZenohOptions.from_args(args)) as session:
        index = cfg.index if cfg.index is not None else pick_index()
        worker = Worker(
            session,
            cfg.pool,
            index,
            env,
            {"env_id": cfg.env_id, "env_kwargs": jsonable(kwargs), **_settings(env)},
            stop,
        )
        try:
            worker.serve()
        finally:
            worker.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.worker``: the worker alone (``python -m sim worker`` is the usual door)."""
    from sim.config import parse_config

    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m sim.worker", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_arguments(parser)
    cfg, args = parse_config(parser, argv, WorkerConfig.from_args)
    setup_logging(args.verbose)
    return run(cfg, args)


if __name__ == "__main__":
    sys.exit(main())
