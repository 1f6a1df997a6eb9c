"""Fly a policy for N seeded runs per arena, from fixed start poses, until the first collision or the cap.

Run ``i`` of an arena resets the env with ``seed = base_seed + i`` and ``options={"start_index": i}``,
so every policy (learnt or baseline) starts from the same poses. Safe flight is accounted with
:class:`shared.msf.FlightAccount` from the env's reported pose (horizontal path length until the
first collision or the cap), the paper's MSF definition, with net progress beside it.

The policy sees what the pilot would see: with ``depth="sim-truth"`` the env's own observation
(metric depth -> the view contract); with any other backend, the rendered RGB frame at the
current pose goes through the camera JPEG (quality 85, the simulator's stream) and the pilot's own
frame -> depth -> view function (:class:`gcs.train.estimated.PilotView`), exactly as in ``gcs fly``.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from shared.grid import ActionGrid
from shared.msf import FlightAccount

log = logging.getLogger(__name__)

DEFAULT_ENV_ID = "sim:MavNav-v0"
BASELINES = ("random", "straight", "heuristic")


class Actor(Protocol):
    """One view in, one action out (the pilot's interface: ``gcs.policy.files.Policy`` fits)."""

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]: ...


class RandomActor:
    """Uniform over the 49 actions, from its own seeded generator."""

    name = "random"

    def __init__(self, seed: int = 0, n_actions: int = 49) -> None:
        self.rng = np.random.default_rng(seed)
        self.n = n_actions

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        return int(self.rng.integers(self.n)), np.full(self.n, 1.0 / self.n, np.float32)


class StraightActor:
    """Always the centre cell: fly straight ahead."""

    name = "straight"

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        p = np.zeros(49, np.float32)
        a = ActionGrid().straight_action
        p[a] = 1.0
        return a, p


def make_actor(
    spec: str, contract: dict[str, Any] | None, seed: int, device: str = "cpu"
) -> tuple[str, Actor]:
    """``random`` | ``straight`` | ``heuristic`` | a policy path -> (label, actor); a policy on ``device``."""
    if spec == "random":
        return "random", RandomActor(seed)
    if spec == "straight":
        return "straight", StraightActor()
    if spec == "heuristic":
        # The pilot's own baseline, so eval and flight share one free-space heuristic.
        from gcs.pilot.heuristic import HeuristicPolicy

        return "heuristic", HeuristicPolicy()
    from pathlib import Path

    from gcs.policy.files import ContractMismatchError, contract_diff, load_policy

    pol = load_policy(spec, expected_contract=None, device=device)
    if contract is not None:
        diffs = contract_diff(contract, pol.contract)
        # A step-trained policy may be flown in rc mode on purpose (issue 7 measures that transfer);
        # any other difference (view, grid, input) would make the numbers meaningless.
        motion = [d for d in diffs if d.startswith(("motion", "rc."))]
        other = [d for d in diffs if d not in motion]
        if other:
            raise ContractMismatchError(spec, other)
        if motion:
            log.warning(
                "%s: flown under another motion mode than it was trained in: %s", spec, "; ".join(motion)
            )
    p = Path(spec).resolve()
    # Name a run's files after the run: runs/dppo-meta/policy.pt and .../checkpoints/latest.zip -> dppo-meta.
    if p.stem == "policy":
        return p.parent.name, pol
    if p.parent.name == "checkpoints":
        return f"{p.parent.parent.name}@{p.stem}", pol
    return p.stem, pol


@dataclass
class RunRecord:
    """One flight. Distances in metres, positions in the arena's world frame (x, y)."""

    arena: str
    density: str
    policy: str
    depth: str
    mode: str
    run: int
    seed: int
    start_index: int
    safe_flight_m: float
    collided: bool
    capped: bool
    steps: int
    max_reach_m: float
    area_m2: float
    env_safe_flight_m: float
    wall_s: float
    path: list[tuple[float, float]] = field(default_factory=list)
    collision_xy: tuple[float, float] | None = None

    def to_dict(self, with_path: bool = True) -> dict[str, Any]:
        d = asdict(self)
        if not with_path:
            d.pop("path")
        return d


ViewFn = Callable[[Any, np.ndarray], np.ndarray]
#: Called at every decision with (the view, the action, its probabilities, the info of the frame
#: the view was made from: pose, free-space centre...), before the move is flown.
StepObserver = Callable[[np.ndarray, int, np.ndarray, dict[str, Any]], None]


def sim_truth_view(env: Any, obs: np.ndarray) -> np.ndarray:
    return np.asarray(obs)[0]


def backend_view(backend: Any, frame_size: tuple[int, int], jpeg_quality: int | None = 85) -> ViewFn:
    """A view function that renders RGB at the current pose and makes the pilot's view of it.

    The frame goes through the camera JPEG at ``jpeg_quality`` (the simulator's stream: 85) and
    the pilot's own frame -> view function (:class:`gcs.train.estimated.PilotView`); None skips
    the JPEG.
    """
    from gcs.train.estimated import PilotView

    pv = PilotView(backend, frame_size, jpeg_quality)

    def view(env: Any, obs: np.ndarray) -> np.ndarray:
        return pv.render(env)

    return view


def fly(
    env: Any,
    actor: Actor,
    view_fn: ViewFn,
    *,
    seed: int,
    start_index: int,
    cap_m: float,
    max_steps: int,
    label: dict[str, Any],
    observer: StepObserver | None = None,
    start_yaw_offset_deg: float = 0.0,
) -> RunRecord:
    """One run from start pose ``start_index`` until the first collision, the cap or ``max_steps``.

    ``start_yaw_offset_deg`` turns the start pose (180: the same place, the other way round a loop).
    """
    t0 = time.monotonic()
    options: dict[str, Any] = {"start_index": start_index}
    if start_yaw_offset_deg:
        p = env.unwrapped.start_pose(start_index)
        options = {"pose": (p.x, p.y, p.z, (p.yaw_deg + start_yaw_offset_deg) % 360.0)}
    obs, info = env.reset(seed=seed, options=options)
    acc = FlightAccount(cap_m=cap_m)
    x, y = float(info["pose"][0]), float(info["pose"][1])
    acc.add(x, y)
    env_sf = 0.0
    steps = 0
    collision: tuple[float, float] | None = None
    while steps < max_steps and not acc.done:
        view = view_fn(env, obs)
        action, probs = actor.act(view)
        if observer is not None:
            observer(view, int(action), probs, info)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        x, y = float(info["pose"][0]), float(info["pose"][1])
        acc.add(x, y)
        env_sf = float(info.get("safe_flight_m", info.get("distance_m", math.nan)))
        if terminated:
            acc.collide()
            collision = (x, y)
            break
        if truncated:
            break
    return RunRecord(
        **label,
        seed=seed,
        start_index=start_index,
        safe_flight_m=acc.safe_flight_m,
        collided=acc.collided,
        capped=acc.capped,
        steps=steps,
        max_reach_m=acc.max_reach_m,
        area_m2=acc.area_m2,
        env_safe_flight_m=env_sf,
        wall_s=time.monotonic() - t0,
        path=[(round(p[0], 3), round(p[1], 3)) for p in acc.path],
        collision_xy=collision,
    )


@dataclass
class EvalSpec:
    """What to evaluate: arenas x policies, N runs each from the same seeded start poses."""

    arenas: list[tuple[str, str]]
    policies: list[str]
    runs: int = 10
    seed: int = 0
    cap_m: float = 5000.0
    mode: str = "step"
    depth: str = "sim-truth"
    frame_size: tuple[int, int] = (320, 240)
    #: JPEG quality of the rendered frame before the depth backend (the camera stream's; None: raw).
    jpeg_quality: int | None = 85
    env_id: str = DEFAULT_ENV_ID
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    max_steps: int | None = None
    step_m: float = 0.4
    #: Turn every start pose by this much (deg; 180 flies each start the other way round).
    start_yaw_offset_deg: float = 0.0
    #: Where learnt policies run (a resolved ``gcs.device`` string: ``cpu``, ``cuda:0``).
    device: str = "cpu"

    def steps_limit(self) -> int:
        # Every action flies one step_m horizontally: the cap is reached in cap/step_m steps (+ margin).
        return self.max_steps or math.ceil(self.cap_m / self.step_m * 1.2) + 10


def eval_contract(spec: EvalSpec) -> dict[str, Any]:
    """The contract a policy must have been trained under to be flown in this evaluation."""
    from gcs.policy.files import make_contract

    if spec.mode == "rc":
        return make_contract(motion="rc", rc_period_s=float(spec.env_kwargs.get("rc_period_s", 0.5)))
    return make_contract(motion="step", grid=ActionGrid(step_m=spec.step_m))


def evaluate(
    spec: EvalSpec, backend: Any | None = None, progress: Callable[[RunRecord], None] | None = None
) -> tuple[list[RunRecord], dict[str, Any]]:
    """Fly every (arena, policy, run); returns the records and an arena map per arena (for plots).

    ``backend`` (a ``gcs.depth`` backend) turns rendered RGB into the view; None or
    ``spec.depth == "sim-truth"`` uses the env's own observation.
    """
    contract = eval_contract(spec)
    actors = [make_actor(p, contract, spec.seed, spec.device) for p in spec.policies]
    if backend is None or spec.depth == "sim-truth":
        view_fn: ViewFn = sim_truth_view
    else:
        view_fn = backend_view(backend, spec.frame_size, spec.jpeg_quality)
    records: list[RunRecord] = []
    maps: dict[str, Any] = {}
    limit = spec.steps_limit()
    for arena, density in spec.arenas:
        env = gym.make(
            spec.env_id,
            arena=arena,
            density=density,
            seed=spec.seed,
            obs="depth",
            mode=spec.mode,
            max_steps=limit,
            cap_m=spec.cap_m,
            **spec.env_kwargs,
        )
        try:
            key = f"{arena}:{density}"
            for label, actor in actors:
                if isinstance(actor, RandomActor):
                    actor.rng = np.random.default_rng(spec.seed)  # same draws in every arena
                for i in range(spec.runs):
                    rec = fly(
                        env,
                        actor,
                        view_fn,
                        seed=spec.seed + i,
                        start_index=i,
                        start_yaw_offset_deg=spec.start_yaw_offset_deg,
                        cap_m=spec.cap_m,
                        max_steps=limit,
                        label={
                            "arena": arena,
                            "density": density,
                            "policy": label,
                            "depth": spec.depth,
                            "mode": spec.mode,
                            "run": i,
                        },
                    )
                    records.append(rec)
                    if progress is not None:
                        progress(rec)
            um = getattr(env.unwrapped, "arena_map", None)
            maps[key] = um() if callable(um) else None
        finally:
            env.close()
    return records, maps


def _eval_cell(
    spec: EvalSpec, backend_factory: Callable[[], Any] | None
) -> tuple[list[RunRecord], dict[str, Any], dict[str, float]]:
    """One (arena, policy) cell in a worker process: its own env, actor and depth backend.

    Also returns this process's CUDA memory figures (empty on the CPU): each worker on a GPU
    holds its own CUDA context, and the parent logs what each one took.
    """
    import torch

    from gcs.device import cuda_memory

    torch.set_num_threads(1)  # one process per core: the cells are the parallelism
    records, maps = evaluate(spec, backend_factory() if backend_factory is not None else None)
    return records, maps, cuda_memory(spec.device)


def evaluate_parallel(
    spec: EvalSpec,
    jobs: int,
    backend_factory: Callable[[], Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[RunRecord], dict[str, Any]]:
    """:func:`evaluate` with the (arena, policy) cells spread over ``jobs`` processes.

    Each cell flies the same seeds and start poses as in one process, so the records are the same
    (and come back in the same order); ``backend_factory`` (picklable) builds each worker's depth
    backend, since a loaded network does not cross a process boundary. ``progress`` gets one line
    per finished cell, with the elapsed time and an estimate of the rest.
    """
    cells = [replace(spec, arenas=[a], policies=[p]) for a in spec.arenas for p in spec.policies]
    if jobs <= 1 or len(cells) == 1:
        backend = backend_factory() if backend_factory is not None else None
        return evaluate(spec, backend)
    from gcs.device import format_cuda_memory

    results: dict[int, tuple[list[RunRecord], dict[str, Any], dict[str, float]]] = {}
    t0 = time.monotonic()
    # spawn: a forked pybullet or torch state is not safe to reuse in a child.
    with ProcessPoolExecutor(min(jobs, len(cells)), mp_context=mp.get_context("spawn")) as ex:
        futures = {ex.submit(_eval_cell, c, backend_factory): i for i, c in enumerate(cells)}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            if progress is not None:
                done, elapsed = len(results), time.monotonic() - t0
                recs = results[i][0]
                mean = sum(r.safe_flight_m for r in recs) / max(len(recs), 1)
                a, d = cells[i].arenas[0]
                progress(
                    f"cell {done}/{len(cells)} {a}:{d} {recs[0].policy if recs else cells[i].policies[0]}: "
                    f"MSF {mean:.1f} m; {elapsed / 60:.1f} min elapsed, about "
                    f"{elapsed / done * (len(cells) - done) / 60:.1f} min to go"
                )
                mem = format_cuda_memory(f"cell {done}/{len(cells)} worker", results[i][2])
                if mem:
                    progress(mem)
    records: list[RunRecord] = []
    maps: dict[str, Any] = {}
    for i in range(len(cells)):
        recs, cell_maps, _ = results[i]
        records += recs
        for k, v in cell_maps.items():
            maps.setdefault(k, v)
    return records, maps
