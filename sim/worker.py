"""``python -m sim worker --pool NAME``: one simulator env served to a remote trainer over Zenoh.

Serves ``reset``, ``step`` and ``info`` queryables on ``TrainKeys(pool)`` for worker number ``n``
and holds the liveliness token ``TrainKeys(pool).alive(n)`` while it serves. Observations travel
as raw uint8 bytes; the episode auto-resets like SB3's SubprocVecEnv (the terminal observation
follows the new one in the same reply). The protocol is described in ``gcs/train/remote.py``;
both sides must agree (version ``PROTOCOL_V``).

Queries are handed from Zenoh's callback threads to the main thread through a queue, so the env
is only ever touched by one thread and Ctrl-C / SIGTERM stop the worker cleanly.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import secrets
import signal
import socket
import sys
import threading
from typing import Any

import gymnasium as gym
import numpy as np
import zenoh

from shared.keys import TrainKeys
from shared.logs import setup_logging
from shared.transport import ZenohOptions, add_zenoh_args, open_session

log = logging.getLogger(__name__)

PROTOCOL_V = 1
DEFAULT_ENV_ID = "sim:MavNav-v0"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pool", default="default", help="worker pool name (train/<pool>/... keys)")
    parser.add_argument(
        "--index",
        type=int,
        default=None,
        help="worker number in the pool (default: lowest number not alive now)",
    )
    parser.add_argument(
        "--env-id", default=DEFAULT_ENV_ID, help=f"Gymnasium env id (default: {DEFAULT_ENV_ID})"
    )
    parser.add_argument("--arena", default=None, help="arena name (env kwarg)")
    parser.add_argument("--density", default=None, help="obstacle density (env kwarg)")
    parser.add_argument("--obs", default=None, choices=["depth", "rgb"], help="observation kind (env kwarg)")
    parser.add_argument("--mode", default=None, choices=["step", "rc"], help="motion mode (env kwarg)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (env kwarg)")
    parser.add_argument("--cap-m", type=float, default=None, help="distance cap per episode, m (env kwarg)")
    parser.add_argument("--env-kwargs", default="{}", help="extra env kwargs as a JSON object")
    # The dispatcher may or may not have added the Zenoh flags to this (sub)parser already.
    if "--connect" not in parser._option_string_actions:
        add_zenoh_args(parser)


def env_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = json.loads(args.env_kwargs or "{}")
    if not isinstance(kw, dict):
        raise ValueError("--env-kwargs must be a JSON object")
    for name in ("arena", "density", "obs", "mode", "max_steps", "cap_m"):
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    return kw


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


def _space_desc(space: gym.spaces.Box) -> dict[str, Any]:
    low = np.asarray(space.low)
    high = np.asarray(space.high)
    return {
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        # A uniform bound travels as one number (a 128x128 list would be 16 k numbers).
        "low": low.flat[0].item() if np.all(low == low.flat[0]) else low.tolist(),
        "high": high.flat[0].item() if np.all(high == high.flat[0]) else high.tolist(),
    }


class Worker:
    """One env behind three queryables. ``serve()`` runs until ``stop()``."""

    def __init__(
        self, session: zenoh.Session, pool: str, index: int, env: gym.Env[Any, Any], env_desc: dict[str, Any]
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
        self._stop = threading.Event()
        obs_space = env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or not isinstance(env.action_space, gym.spaces.Discrete):
            raise TypeError("a training worker serves a Box observation and a Discrete action space")
        self.obs_space = obs_space
        self.n_actions = int(env.action_space.n)
        self._qs = [
            session.declare_queryable(self.keys.reset(index), lambda q: self._q.put(("reset", q))),
            session.declare_queryable(self.keys.step(index), lambda q: self._q.put(("step", q))),
            session.declare_queryable(self.keys.info(index), lambda q: self._q.put(("info", q))),
        ]
        # Liveliness last: a trainer that sees the token finds the queryables already there.
        self._token = session.liveliness().declare_token(self.keys.alive(index))
        log.info("worker %d of pool %r serving %s", index, pool, env_desc.get("env_id"))

    def stop(self) -> None:
        self._stop.set()
        self._q.put(None)

    def close(self) -> None:
        self._token.undeclare()
        for q in self._qs:
            q.undeclare()
        self.env.close()

    def _obs_bytes(self, obs: Any) -> bytes:
        arr = np.ascontiguousarray(obs, dtype=self.obs_space.dtype)
        if arr.shape != self.obs_space.shape:
            raise ValueError(
                f"env returned observation of shape {arr.shape}, space says {self.obs_space.shape}"
            )
        return arr.tobytes()

    @staticmethod
    def _body(query: zenoh.Query) -> dict[str, Any]:
        if query.payload is None:
            return {}
        raw = query.payload.to_bytes()
        out = json.loads(raw) if raw else {}
        if not isinstance(out, dict):
            raise ValueError("query payload must be a JSON object")
        return out

    def handle(self, kind: str, query: zenoh.Query) -> None:
        try:
            body = self._body(query)
            if kind == "info":
                desc = {
                    "v": PROTOCOL_V,
                    **self.env_desc,
                    "observation_space": _space_desc(self.obs_space),
                    "n_actions": self.n_actions,
                    "pid": os.getpid(),
                    "host": socket.gethostname(),
                    "client": self.client,
                    "steps": self.steps,
                }
                query.reply(query.key_expr, json.dumps(desc).encode())
            elif kind == "reset":
                client = body.get("client")
                if client != self.client:
                    log.info("worker %d: now serving trainer %s", self.index, client)
                    self.client = client
                seed = body.get("seed")
                options = body.get("options") or None
                obs, info = self.env.reset(seed=None if seed is None else int(seed), options=options)
                self.needs_reset = False
                head = {"v": PROTOCOL_V, "info": jsonable(info)}
                query.reply(query.key_expr, self._obs_bytes(obs), attachment=json.dumps(head).encode())
            elif kind == "step":
                if self.needs_reset:
                    raise RuntimeError("step before reset")
                action = int(body["action"])
                obs, reward, terminated, truncated, info = self.env.step(action)
                self.steps += 1
                payload = self._obs_bytes(obs)
                att: dict[str, Any] = {
                    "v": PROTOCOL_V,
                    "reward": float(reward),
                    "terminated": bool(terminated),
                    "truncated": bool(truncated),
                    "info": jsonable(info),
                }
                if terminated or truncated:
                    new_obs, reset_info = self.env.reset()
                    payload = self._obs_bytes(new_obs) + payload
                    att["reset_info"] = jsonable(reset_info)
                query.reply(query.key_expr, payload, attachment=json.dumps(att).encode())
        except Exception as e:
            log.warning("worker %d: %s query failed: %s", self.index, kind, e)
            query.reply_err(f"{type(e).__name__}: {e}".encode())

    def serve(self) -> None:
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


def run(args: argparse.Namespace) -> int:
    TrainKeys(args.pool)  # refuse a bad pool name before the env is built
    kwargs = env_kwargs_from_args(args)
    env = gym.make(args.env_id, **kwargs)
    with open_session(ZenohOptions.from_args(args)) as session:
        index = args.index if args.index is not None else pick_index()
        worker = Worker(
            session, args.pool, index, env, {"env_id": args.env_id, "env_kwargs": jsonable(kwargs)}
        )

        def _on_signal(signum: int, _frame: Any) -> None:
            log.info("worker %d: signal %d, stopping", index, signum)
            worker.stop()

        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
        try:
            worker.serve()
        finally:
            worker.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.worker", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_arguments(parser)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
