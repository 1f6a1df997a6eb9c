"""How well the metric student makes version-2 views, against the simulator's depth, frame by frame.

    .venv/bin/python -m analysis.metric_views --steps 300

Flies the shipped policy on simulator depth (30 % random moves, so near-wall frames are in the
sample, as ``analysis.view_versions`` does) through held-out arenas. At every frame it renders the
pilot's 320x240 camera frame, passes it through the camera JPEG (q85) and makes the view four
ways: from the simulator's depth (version 1 and 2), from the relative student (version 1, what
flies today) and from the metric student (versions 1 and 2), each through the pilot's own
frame -> view function. Printed per arena:

- how often the frame's every point is nearer than ``far_ref_m`` (version 2's "all near" case:
  the view's 2nd percentile of inverse depth above ``1 / far_ref_m``) by the truth and by the
  metric student, and how often the student finds the truth's cases (recall) and is right when
  it says so (precision);
- the mean absolute difference of each estimated view from the truth's view of the same version
  (0..1 units), and how often the policy's most likely move on it equals its move on the truth's.
"""

from __future__ import annotations

import numpy as np

from analysis.frames import Walk, frames_parser, pct, print_table


def compare(policy_path: str, arena: str, steps: int, seed: int) -> dict[str, float]:
    from gcs.assets import shipped_metric_student, shipped_student
    from gcs.depth import make_backend
    from gcs.policy.files import load_policy
    from gcs.train.estimated import PilotView
    from shared.camera import STREAM_JPEG_QUALITY, decode_jpeg, encode_jpeg
    from shared.view import (
        DEFAULT_CONTRACT,
        FAR_REF_CONTRACT,
        METRIC_SPAN_MIN,
        depth_to_view,
        to_inverse,
        view_to_uint8,
    )

    pol = load_policy(policy_path)
    rel = make_backend("student", shipped_student(), threads=1, engine="onnxruntime")
    met = make_backend("student", shipped_metric_student(), threads=1, engine="onnxruntime")
    # No JPEG inside PilotView: the frame is JPEG'd once here, so every view sees the same pixels.
    views = {
        "rel v1": PilotView(rel, jpeg_quality=None),
        "metric v1": PilotView(met, jpeg_quality=None),
        "metric v2": PilotView(met, jpeg_quality=None, view=FAR_REF_CONTRACT),
    }
    truth_of = {"rel v1": "v1", "metric v1": "v1", "metric v2": "v2"}
    far_inv = 1.0 / FAR_REF_CONTRACT.far_ref_m
    walk = Walk(arena, seed)
    env = walk.env
    err = {k: 0.0 for k in views}
    same_move = {k: 0 for k in views}
    near_truth = near_metric = near_both = 0
    try:
        for _ in range(steps):
            rgb, depth = env.unwrapped.render_rgbd(320, 240)  # type: ignore[attr-defined]
            rgb = decode_jpeg(encode_jpeg(rgb, STREAM_JPEG_QUALITY))
            truth = {
                v: view_to_uint8(depth_to_view(depth, "metric", METRIC_SPAN_MIN, contract=c))
                for v, c in (("v1", DEFAULT_CONTRACT), ("v2", FAR_REF_CONTRACT))
            }
            moves = {v: pol.act(t)[0] for v, t in truth.items()}
            for k, pv in views.items():
                made = pv(rgb)
                ref = truth[truth_of[k]]
                err[k] += float(np.mean(np.abs(made.astype(np.float32) - ref.astype(np.float32)))) / 255.0
                same_move[k] += int(pol.act(made)[0] == moves[truth_of[k]])
            t_near = float(np.percentile(to_inverse(depth, "metric"), 2.0)) > far_inv
            m_near = float(np.percentile(to_inverse(met.estimate(rgb), "metric"), 2.0)) > far_inv
            near_truth += int(t_near)
            near_metric += int(m_near)
            near_both += int(t_near and m_near)
            walk.step(moves["v1"])
    finally:
        walk.close()
    out: dict[str, float] = {
        "frames": steps,
        "near_truth": near_truth / steps,
        "near_metric": near_metric / steps,
        "recall": near_both / near_truth if near_truth else float("nan"),
        "precision": near_both / near_metric if near_metric else float("nan"),
    }
    for k in views:
        out[f"err {k}"] = err[k] / steps
        out[f"move {k}"] = same_move[k] / steps
    return out


def main() -> int:
    args = frames_parser(__doc__, steps=300).parse_args()
    print_table(
        "metric_views",
        args,
        [
            "all near: truth / metric student",
            "recall / precision",
            "view error rel v1 / metric v1 / metric v2",
            "same move rel v1 / metric v1 / metric v2",
        ],
        compare,
        lambda r: [
            f"{pct(r['near_truth'], 1)} / {pct(r['near_metric'], 1)}",
            f"{pct(r['recall'])} / {pct(r['precision'])}",
            " / ".join(f"{r['err ' + k]:.3f}" for k in ("rel v1", "metric v1", "metric v2")),
            " / ".join(pct(r["move " + k]) for k in ("rel v1", "metric v1", "metric v2")),
        ],
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
