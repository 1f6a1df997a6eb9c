"""View contract version 2 against version 1 on the frames a policy flies, and a v2 copy to fly.

    .venv/bin/python -m analysis.view_versions --policy models/policy/dppo.pt --steps 400 \
        --restamp runs/view-v2/dppo-v2view.pt

Flies the policy on simulator depth (version-1 views, 30 % random moves so near-wall frames are
in the sample) through held-out arenas and, at every frame, makes both views of the same metric
depth. Printed per arena: the share of frames whose version-2 view differs from the version-1
view, the share where the policy's most likely move differs between them, and the frames whose
every point is nearer than ``far_ref_m`` (where version 2 shows the scene as near).

``--restamp`` also writes the policy's weights with a version-2 contract (its meta says they
were trained on version 1): ``gcs eval --env-kwargs '{"view_version": 2}'`` flies that copy on
version-2 views, to measure what version 2 does to a policy before any training on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis.frames import Walk, frames_parser, pct, print_table


def compare(policy_path: str, arena: str, steps: int, seed: int) -> dict[str, float]:
    from gcs.policy.files import load_policy
    from shared.view import DEFAULT_CONTRACT, FAR_REF_CONTRACT, METRIC_SPAN_MIN, depth_to_view, view_to_uint8

    pol = load_policy(policy_path)
    walk = Walk(arena, seed)
    env = walk.env
    differ = move_differ = all_near = 0
    try:
        for _ in range(steps):
            w, h = env.unwrapped.render_size  # type: ignore[attr-defined]
            _, depth = env.unwrapped.render_rgbd(w, h)  # type: ignore[attr-defined]
            v1 = view_to_uint8(depth_to_view(depth, "metric", METRIC_SPAN_MIN, contract=DEFAULT_CONTRACT))
            v2 = view_to_uint8(depth_to_view(depth, "metric", METRIC_SPAN_MIN, contract=FAR_REF_CONTRACT))
            finite = depth[np.isfinite(depth)]
            all_near += int(finite.size > 0 and float(np.percentile(finite, 98)) < FAR_REF_CONTRACT.far_ref_m)
            differ += int(not np.array_equal(v1, v2))
            a1, _ = pol.act(v1)
            a2, _ = pol.act(v2)
            move_differ += int(a1 != a2)
            walk.step(a1)
    finally:
        walk.close()
    return {
        "frames": steps,
        "view_differs": differ / steps,
        "move_differs": move_differ / steps,
        "all_near": all_near / steps,
    }


def restamp(policy_path: str, out: Path) -> Path:
    from gcs.policy.files import load_policy, save_policy
    from shared.view import FAR_REF_CONTRACT

    pol = load_policy(policy_path)
    contract = {**pol.contract, "view": FAR_REF_CONTRACT.to_dict()}
    meta = {**pol.meta, "restamped_from": str(policy_path), "trained_on_view_version": pol.view.version}
    out.parent.mkdir(parents=True, exist_ok=True)
    return save_policy(out, pol.net, contract, meta, mirror_average=pol.mirror_average)


def main() -> int:
    ap = frames_parser(__doc__, steps=400)
    ap.add_argument("--restamp", type=Path, help="also write the weights with a version-2 contract here")
    args = ap.parse_args()
    print_table(
        "view_versions",
        args,
        ["v2 view differs", "most likely move differs", "every point nearer than far_ref_m"],
        compare,
        lambda r: [pct(r["view_differs"], 1), pct(r["move_differs"], 1), pct(r["all_near"], 1)],
    )
    if args.restamp:
        print(f"version-2 copy of the weights: {restamp(args.policy, args.restamp)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
