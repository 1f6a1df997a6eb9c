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
  (0..1 units), and how often the policy's most likely move on it equals its move on the truth's;
  last in each, the env's metric error model (the metric student's fit, what version-2 training
  can use instead of the student) on the simulator's depth of the same frame at the render size:
  how close the imitation's errors come to the student's.
"""

from __future__ import annotations

import numpy as np

from analysis.frames import Walk, frames_parser, pct, print_table

#: The views compared with the truth's: the students' through the pilot's path, and the env's
#: metric error model (``models/student/metric_error_model.json``) on the simulator's depth.
KINDS = ("rel v1", "metric v1", "metric v2", "model v2")


def view_error(made: np.ndarray, ref: np.ndarray) -> float:
    """Mean absolute difference of two uint8 views, in the view's 0..1 units."""
    return float(np.mean(np.abs(made.astype(np.float32) - ref.astype(np.float32)))) / 255.0


def compare(policy_path: str, arena: str, steps: int, seed: int) -> dict[str, float]:
    import gymnasium as gym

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
    # The env's metric error model (the metric student's fit) on the same poses, in an env of its
    # own so that its draws never move the walk: its view of each frame at the render size.
    name, _, density = arena.partition(":")
    model_env = gym.make(
        "sim:MavNav-v0",
        arena=name,
        density=density or "medium",
        seed=seed,
        view_version=2,
        randomisation={"estimator": str(shipped_metric_student().with_name("metric_error_model.json"))},
    )
    model = model_env.unwrapped
    model.reset(seed=seed)
    err = {k: 0.0 for k in (*views, "model v2")}
    same_move = {k: 0 for k in (*views, "model v2")}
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
                err[k] += view_error(made, ref)
                same_move[k] += int(pol.act(made)[0] == moves[truth_of[k]])
            t_near = float(np.percentile(to_inverse(depth, "metric"), 2.0)) > far_inv
            m_near = float(np.percentile(to_inverse(met.estimate(rgb), "metric"), 2.0)) > far_inv
            near_truth += int(t_near)
            near_metric += int(m_near)
            near_both += int(t_near and m_near)
            _, small = env.unwrapped.render_rgbd(*env.unwrapped.render_size)  # type: ignore[attr-defined]
            ref = view_to_uint8(depth_to_view(small, "metric", METRIC_SPAN_MIN, contract=FAR_REF_CONTRACT))
            made = view_to_uint8(model._depth_view(small))  # type: ignore[attr-defined]
            err["model v2"] += view_error(made, ref)
            same_move["model v2"] += int(pol.act(made)[0] == pol.act(ref)[0])
            walk.step(moves["v1"])
    finally:
        walk.close()
        model_env.close()
    out: dict[str, float] = {
        "frames": steps,
        "near_truth": near_truth / steps,
        "near_metric": near_metric / steps,
        "recall": near_both / near_truth if near_truth else float("nan"),
        "precision": near_both / near_metric if near_metric else float("nan"),
    }
    for k in err:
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
            "view error rel v1 / metric v1 / metric v2 / error model v2",
            "same move rel v1 / metric v1 / metric v2 / error model v2",
        ],
        compare,
        lambda r: [
            f"{pct(r['near_truth'], 1)} / {pct(r['near_metric'], 1)}",
            f"{pct(r['recall'])} / {pct(r['precision'])}",
            " / ".join(f"{r['err ' + k]:.3f}" for k in KINDS),
            " / ".join(pct(r["move " + k]) for k in KINDS),
        ],
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
