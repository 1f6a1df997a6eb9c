"""How left-right symmetric a policy is, on held-out views the pilot would see.

    .venv/bin/python -m analysis.symmetry --policy models/policy/dppo.pt [--policy other.pt] [--views 1000]

A mirror image of an indoor scene is as likely as the scene, so a good policy should act on the
mirrored view as it acts on the view, mirrored: ``pi(flip x)[mirror a] == pi(x)[a]``. Views are
collected by flying the first policy (30 % random moves, so near-wall views are in the sample)
through the held-out arenas (hallway, testbed medium, warehouse) with the student depth network
on the pilot's path (320x240 JPEG q85); every policy is then measured on the same views.
Printed per policy: the max and mean over views of ``max_a |pi(flip x)[mirror a] - pi(x)[a]|``,
how often the chosen move on the flipped view is the mirror of the chosen move, and the share
of left and right turns among the chosen moves.
"""

from __future__ import annotations

import argparse
import os

import numpy as np


def collect_views(policy_path: str, n: int, seed: int) -> np.ndarray:
    import gymnasium as gym

    from gcs.depth import make_backend
    from gcs.policy.files import load_policy
    from gcs.train.estimated import PilotView

    pol = load_policy(policy_path)
    pv = PilotView(make_backend("student", engine="onnxruntime", threads=1))
    rng = np.random.default_rng(seed)
    arenas = [("hallway", "medium"), ("testbed", "medium"), ("warehouse", "medium")]
    views: list[np.ndarray] = []
    for k, (arena, density) in enumerate(arenas):
        want = n // len(arenas) + (1 if k < n % len(arenas) else 0)
        env = gym.make("sim:MavNav-v0", arena=arena, density=density, seed=seed, obs="depth", max_steps=400)
        try:
            env.reset(seed=seed, options={"start_index": 0})
            got = 0
            start = 1
            while got < want:
                view = pv.render(env)
                views.append(view)
                got += 1
                a = int(rng.integers(49)) if rng.random() < 0.3 else pol.act(view)[0]
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    env.reset(seed=seed + start, options={"start_index": start})
                    start += 1
        finally:
            env.close()
    return np.stack(views)


def measure(policy_path: str, views: np.ndarray) -> dict[str, float]:
    import torch

    from gcs.policy.files import load_policy
    from shared.grid import ActionGrid

    pol = load_policy(policy_path)
    grid = ActionGrid()
    mirror = np.array([grid.mirror(a) for a in range(grid.n_actions)])
    yaw = np.array([grid.decode(a).yaw_deg for a in range(grid.n_actions)])
    with torch.inference_mode():
        p = np.stack([pol.probs(v) for v in views])
        q = np.stack([pol.probs(np.ascontiguousarray(v[:, ::-1])) for v in views])[:, mirror]
    per_view = np.abs(q - p).max(axis=1)
    a, b = p.argmax(1), q.argmax(1)
    return {
        "max": float(per_view.max()),
        "mean": float(per_view.mean()),
        "same_move": float((a == b).mean()),
        "left": float((yaw[a] < 0).mean()),
        "right": float((yaw[a] > 0).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--policy", action="append", required=True, help="policy file (repeatable)")
    ap.add_argument("--views", type=int, default=1000, help="held-out views (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the collection flights (default 0)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    views = collect_views(args.policy[0], args.views, args.seed)
    print(f"left-right symmetry on {len(views)} held-out pilot views (load average {load:.2f})")
    print(
        "| policy | max_x max_a abs(pi(flip x)[mirror a] - pi(x)[a]) | mean | mirrored move chosen "
        "| left turns | right turns |"
    )
    print("|---|---|---|---|---|---|")
    for path in args.policy:
        m = measure(path, views)
        print(
            f"| {path} | {m['max']:.4f} | {m['mean']:.4f} | {100 * m['same_move']:.1f} % | "
            f"{100 * m['left']:.1f} % | {100 * m['right']:.1f} % |"
        )


if __name__ == "__main__":
    main()
