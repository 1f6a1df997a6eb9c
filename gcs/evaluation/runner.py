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

import functools
import logging
import math
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from gcs.evaluation.spec import BASELINES, EvalSpec
from gcs.pilot.reflex import KeepLast, Reflex, needs_metric
from shared.baselines import RandomActor, StraightActor
from shared.camera import STREAM_JPEG_QUALITY
from shared.grid import ActionGrid
from shared.lifecycle import end_with_parent
from shared.msf import FlightAccount
from shared.sim_env import extras, pose_xy
from shared.view import DEFAULT_CONTRACT, ViewContract

log = logging.getLogger(__name__)


class Actor(Protocol):
    """One view in, one action out (the pilot's interface: ``gcs.policy.files.Policy`` fits)."""

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]: ...


def make_actor(
    spec: str, contract: dict[str, Any] | None, seed: int, device: str = "cpu"
) -> tuple[str, Actor]:
    """``random`` | ``straight`` | ``heuristic`` | a policy path -> (label, actor); a policy on ``device``.

    The baselines have one implementation each: ``shared.baselines`` (random, straight) and the
    pilot's ``gcs.pilot.heuristic`` (heuristic).
    """
    if spec == "random":
        return "random", RandomActor(seed)
    if spec == "straight":
        return "straight", StraightActor()
    if spec == "heuristic":
        # The pilot's own baseline, so eval and flight share one free-space heuristic.
        from gcs.pilot.heuristic import HeuristicPolicy

        return "heuristic", HeuristicPolicy()
    from pathlib import Path

    from gcs.policy.files import load_policy

    pol = load_policy(spec, expected_contract=None, device=device)
    if contract is not None:
        check_contract(spec, pol.contract, contract)
    p = Path(spec).resolve()
    # Name a run's files after the run: runs/dppo-meta/policy.pt and .../checkpoints/latest.zip -> dppo-meta.
    if p.stem == "policy":
        return p.parent.name, pol
    if p.parent.name == "checkpoints":
        return f"{p.parent.parent.name}@{p.stem}", pol
    return p.stem, pol


def check_contract(name: str, trained: dict[str, Any], here: dict[str, Any]) -> None:
    """Refuse (``ContractMismatchError``) a policy whose contract differs from the env's but in motion.

    A step-trained policy may be flown in rc mode on purpose (that transfer is measured); any other
    difference (view, grid and its step, input) would make the numbers meaningless.
    """
    from gcs.policy.files import ContractMismatchError, contract_diff

    diffs = contract_diff(here, trained)
    motion = [d for d in diffs if d.startswith(("motion", "rc."))]
    other = [d for d in diffs if d not in motion]
    if other:
        raise ContractMismatchError(name, other)
    if motion:
        log.warning("%s: flown under another motion mode than it was trained in: %s", name, "; ".join(motion))


def is_baseline(policy: str) -> bool:
    return policy in BASELINES


def resolve_step_m(spec: EvalSpec) -> EvalSpec:
    """``spec`` with ``step_m`` set: as given, else the learnt policies' (all must agree), else 0.4.

    A policy trained with another step length is flown with that step, and the baselines beside
    it with the same one, so their numbers compare; policies trained with different steps cannot
    share one evaluation and are refused with their steps named.
    """
    from gcs.policy.files import load_policy

    given = spec.env_kwargs.get("step_m")
    if given is not None:
        if spec.step_m is not None and float(given) != float(spec.step_m):
            raise ValueError(f"step {spec.step_m} m and env kwarg step_m {given} m disagree: give one")
        return replace(spec, step_m=float(given))
    if spec.step_m is not None:
        return spec
    steps: dict[str, float] = {}
    for p in spec.policies:
        if not is_baseline(p):
            grid = load_policy(p, expected_contract=None).contract.get("grid", {})
            steps[p] = float(grid.get("step_m", ActionGrid().step_m))
    found = sorted(set(steps.values()))
    if len(found) > 1:
        named = ", ".join(f"{p}: {v} m" for p, v in steps.items())
        raise ValueError(
            f"the policies were trained with different step lengths ({named}): evaluate them apart"
        )
    return replace(spec, step_m=found[0] if found else ActionGrid().step_m)


def resolve_view_version(spec: EvalSpec) -> EvalSpec:
    """``spec`` with the env's ``view_version`` set: as given, else the learnt policies' (all agree).

    A version-2 policy flies in a version-2 env without being told twice (the contract check
    would refuse it in a version-1 env); policies of different versions cannot share one
    evaluation (one env makes one view) and are refused with their versions named.
    """
    from gcs.policy.files import load_policy

    if "view_version" in spec.env_kwargs:
        return spec
    versions = {
        p: load_policy(p, expected_contract=None).view.version for p in spec.policies if not is_baseline(p)
    }
    found = sorted(set(versions.values()))
    if len(found) > 1:
        named = ", ".join(f"{p}: version {v}" for p, v in versions.items())
        raise ValueError(f"the policies see different view contract versions ({named}): evaluate them apart")
    if not found or found[0] == 1:
        return spec  # the env's default view is version 1
    return replace(spec, env_kwargs={**spec.env_kwargs, "view_version": found[0]})


def resolve_policies(spec: EvalSpec) -> EvalSpec:
    """``spec`` with what the policies decide resolved: the step (:func:`resolve_step_m`) and the
    view version (:func:`resolve_view_version`)."""
    return resolve_view_version(resolve_step_m(spec))


def needs_metric_depth(spec: EvalSpec) -> bool:
    """Whether ``spec``'s env makes a view that needs metric depth (version 2)."""
    from shared.view import contract_for_version

    return contract_for_version(int(spec.env_kwargs.get("view_version", 1))).needs_metric


def env_kwargs_for(spec: EvalSpec, arena: str, density: str) -> dict[str, Any]:
    """What ``gymnasium.make(spec.env_id, ...)`` gets for one arena (``spec.step_m`` resolved)."""
    kwargs: dict[str, Any] = {
        "arena": arena,
        "density": density,
        "seed": spec.seed,
        "obs": "depth",
        "mode": spec.mode,
        "max_steps": spec.steps_limit(),
        "cap_m": spec.cap_m,
        **spec.env_kwargs,
    }
    if spec.step_m is not None:
        kwargs["step_m"] = spec.step_m
    return kwargs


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
    #: What the reflex did in this run (``pass``/``veto``/``turn``/``forced`` counts); empty without one.
    reflex: dict[str, int] = field(default_factory=dict)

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


def backend_view(
    backend: Any,
    frame_size: tuple[int, int],
    jpeg_quality: int | None = STREAM_JPEG_QUALITY,
    contract: ViewContract = DEFAULT_CONTRACT,
) -> ViewFn:
    """A view function that renders RGB at the current pose and makes the pilot's view of it.

    The frame goes through the camera JPEG at ``jpeg_quality`` (the simulator's stream: 85) and
    the pilot's own frame -> view function (:class:`gcs.train.estimated.PilotView`) in the view
    contract ``contract`` (the env's); None skips the JPEG.
    """
    from gcs.train.estimated import PilotView

    pv = PilotView(backend, frame_size, jpeg_quality, contract)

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
    reflex: Reflex | None = None,
    depth_of: Callable[[Any], np.ndarray] | None = None,
    step_mode: bool = True,
) -> RunRecord:
    """One run from start pose ``start_index`` until the first collision, the cap or ``max_steps``.

    ``start_yaw_offset_deg`` turns the start pose (180: the same place, the other way round a loop).
    With a ``reflex``, each decision goes through it on ``depth_of(env)`` (the metric depth of the
    frame the view was made from) as in ``gcs fly --reflex``: a vetoed move is replaced, and a turn
    in place (``env.turn``) takes one step of ``max_steps`` and flies no distance. In ``step_mode``
    each decision is reported flown to the reflex (its memory's dead reckoning); rc mode's
    velocities are not, as ``gcs fly`` does not report them.
    """
    if reflex is not None:
        if depth_of is None:
            raise ValueError("a reflex needs depth_of: the metric depth of each decision's frame")
        reflex.reset()
    t0 = time.monotonic()
    options: dict[str, Any] = {"start_index": start_index}
    if start_yaw_offset_deg:
        p = extras(env).start_pose(start_index)
        options = {"pose": (p.x, p.y, p.z, (p.yaw_deg + start_yaw_offset_deg) % 360.0)}
    obs, info = env.reset(seed=seed, options=options)
    acc = FlightAccount(cap_m=cap_m)
    acc.add(*pose_xy(info))
    env_sf = 0.0
    steps = 0
    collision: tuple[float, float] | None = None
    while steps < max_steps and not acc.done:
        view = view_fn(env, obs)
        action, probs = actor.act(view)
        turn_deg = 0
        if reflex is not None:
            assert depth_of is not None  # checked above
            r = reflex(int(action), probs, depth_of(env))
            action, turn_deg = r.action, r.turn_deg
        if turn_deg:
            obs, _, terminated, truncated, info = extras(env).turn(turn_deg)
        else:
            if observer is not None:
                observer(view, int(action), probs, info)
            obs, _, terminated, truncated, info = env.step(action)
        if reflex is not None and step_mode:
            reflex.flown()
        steps += 1
        x, y = pose_xy(info)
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
        reflex=dict(reflex.counts) if reflex is not None else {},
    )


def _env_depth(env: Any) -> np.ndarray:
    return extras(env).depth_m()


def _last_estimate(keep: KeepLast, env: Any) -> np.ndarray:
    if keep.last is None:
        raise RuntimeError("the depth backend kept no estimate of this frame")
    return keep.last


def eval_contract(spec: EvalSpec) -> dict[str, Any]:
    """The contract of the env this evaluation flies in: made from an instance of its first arena.

    ``spec.step_m`` is taken as given (None: the env's default step), not resolved from policies.
    """
    from gcs.policy.files import contract_from_settings, env_policy_settings

    arena, density = spec.arenas[0]
    env = gym.make(spec.env_id, **env_kwargs_for(spec, arena, density))
    try:
        return contract_from_settings(env_policy_settings(env))
    finally:
        env.close()


def evaluate(
    spec: EvalSpec, backend: Any | None = None, progress: Callable[[RunRecord], None] | None = None
) -> tuple[list[RunRecord], dict[str, Any]]:
    """Fly every (arena, policy, run); returns the records and an arena map per arena (for plots).

    ``backend`` (a ``gcs.depth`` backend) turns rendered RGB into the view; None or
    ``spec.depth == "sim-truth"`` uses the env's own observation.
    """
    from gcs.policy.files import contract_from_settings, env_policy_settings

    spec = resolve_policies(spec)
    # Each learnt policy is checked against the contract of the env it flies in (below).
    actors = [make_actor(p, None, spec.seed, spec.device) for p in spec.policies]
    truth = backend is None or spec.depth == "sim-truth"
    records: list[RunRecord] = []
    maps: dict[str, Any] = {}
    limit = spec.steps_limit()
    for arena, density in spec.arenas:
        env = gym.make(spec.env_id, **env_kwargs_for(spec, arena, density))
        try:
            settings = env_policy_settings(env)
            contract = contract_from_settings(settings)
            # The estimated view follows the env's view contract, which each policy is checked against.
            reflex: Reflex | None = None
            depth_of: Callable[[Any], np.ndarray] | None = None
            view_backend = backend
            if spec.reflex:
                reflex = Reflex(spec.reflex_options, settings.grid)
                if truth:
                    depth_of = _env_depth
                else:
                    # The reflex reads the very estimate the view was made from.
                    needs_metric(backend, f"depth backend {spec.depth!r}")
                    view_backend = keep = KeepLast(backend)
                    depth_of = functools.partial(_last_estimate, keep)
            if truth:
                view_fn: ViewFn = sim_truth_view
            else:
                view_fn = backend_view(view_backend, spec.frame_size, spec.jpeg_quality, settings.view)
            for p, (_label, actor) in zip(spec.policies, actors, strict=True):
                trained = getattr(actor, "contract", None)
                if trained is not None:
                    check_contract(p, trained, contract)
            key = f"{arena}:{density}"
            for label, actor in actors:
                if isinstance(actor, RandomActor):
                    actor.restart(spec.seed)  # same draws in every arena (shared.baselines)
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
                        reflex=reflex,
                        depth_of=depth_of,
                        step_mode=spec.mode == "step",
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


def _init_cell_worker(owner: int) -> None:
    # Ctrl-C reaches the whole process group: the owner stops the cells (see evaluate_parallel).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    end_with_parent(owner)  # and an owner killed outright takes its cells with it


def _stop_pool(ex: ProcessPoolExecutor) -> None:
    """Stop a pool's workers now (Ctrl-C, an error in one cell): cancel what has not started and
    terminate what runs; nothing of theirs is kept."""
    procs = list(getattr(ex, "_processes", {}).values())  # the executor offers no public handle
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(5)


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
    spec = resolve_policies(spec)  # here, once: a cell of baselines alone must fly the same step
    cells = [replace(spec, arenas=[a], policies=[p]) for a in spec.arenas for p in spec.policies]
    if jobs <= 1 or len(cells) == 1:
        backend = backend_factory() if backend_factory is not None else None
        return evaluate(spec, backend)
    from gcs.device import format_cuda_memory

    results: dict[int, tuple[list[RunRecord], dict[str, Any], dict[str, float]]] = {}
    t0 = time.monotonic()
    # spawn: a forked pybullet or torch state is not safe to reuse in a child. The cells ignore
    # SIGINT (a Ctrl-C reaches the whole process group): this process stops them, because a pool
    # whose workers die of KeyboardInterrupt leaves its shutdown waiting forever.
    ex = ProcessPoolExecutor(
        min(jobs, len(cells)),
        mp_context=mp.get_context("spawn"),
        initializer=_init_cell_worker,
        initargs=(os.getpid(),),
    )
    try:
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
    except BaseException:
        _stop_pool(ex)
        raise
    ex.shutdown()
    records: list[RunRecord] = []
    maps: dict[str, Any] = {}
    for i in range(len(cells)):
        recs, cell_maps, _ = results[i]
        records += recs
        for k, v in cell_maps.items():
            maps.setdefault(k, v)
    return records, maps
