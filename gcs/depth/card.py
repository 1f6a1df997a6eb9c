"""The student's model card, written by depth-train / depth-distill from what they measured."""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

from gcs.depth.metrics import NEAR_M


def _near_table(evals: dict[str, Any]) -> str:
    """What the reflex needs of a metric student: how often it reads a near pixel far (reports
    from before session 17 have no such figures: no table)."""
    rows = [(name, s["near_read_far"]) for name, s in evals.items() if "near_read_far" in s]
    if not rows:
        return ""
    bands = list(rows[0][1])
    # Reports from session 17 have no read_near yet: "-" there.
    head = " | ".join(f"{b} read far / near | {b} est/true" for b in bands)
    body = "\n".join(
        f"| {name} | "
        + " | ".join(
            f"{near[b]['read_far']:.1%} / "
            + (f"{near[b]['read_near']:.1%}" if "read_near" in near[b] else "-")
            + f" | {near[b]['median_ratio']:.2f}"
            for b in bands
        )
        + " |"
        for name, near in rows
    )
    return f"""
Near pixels read far (estimate more than 1.5 times the truth) and read near (less than 1/1.5 of
it; `gcs.depth.metrics.near_read_far`), by true depth, with the median ratio of estimate to truth:

| arena | {head} |
|---|{"---|" * (2 * len(bands))}
{body}
"""


def machine() -> str:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}"


def write_card(path: Path, r: dict[str, Any]) -> None:
    """Markdown model card from a training report (see ``gcs.commands.depth_train``)."""
    metric = r.get("output", "inverse") == "metric"
    tr0 = r["train"]
    schedule = (
        f"whichever ran out first, {tr0['steps']} steps or the {tr0['time_budget_s']:.0f} s time budget"
        if tr0["time_budget_s"]
        else f"{tr0['steps']} steps, no time budget"
    )
    distil_note = (
        "\nDistillation's loss is scale-free, so a student distilled from this one is relative again "
        "(its file says so);\na metric student for real frames wants a metric teacher (Depth Anything "
        "V2's metric indoor models), not built yet."
        if metric
        else ""
    )
    rows = "\n".join(
        f"| {name} | {s['student']['abs_rel']:.3f} | {s['student']['delta1']:.3f} | "
        f"{s['prior']['abs_rel']:.3f} | {s['prior']['delta1']:.3f} | {s['student']['frames']} |"
        for name, s in r["eval"].items()
    )
    out_name = Path(r.get("out", "models/student/student.safetensors")).name
    em_name = "metric_error_model" if metric else "error_model"
    if metric:
        output = "inverse depth in 1/m (metric: near = large, positive), which the backend gives as metres"
        view = (
            f'`kind = "metric"`, `span_min = {r["span_min"]:.4g}` 1/m (the view\'s metric minimum span); '
            "it can fly version 2 of the view contract (`shared.view`)"
        )
        loss = (
            "the same terms as the relative student's (they teach the shape) + "
            f"{r['train'].get('metric_weight', 1.0)} x the L1 of log inverse depth against the target "
            "in 1/m (it teaches the scale)"
            + (
                f" + {r['train']['read_far_weight']} x how far too far it reads pixels nearer than "
                f"{NEAR_M:g} m (one-sided: the error the pilot crashes on)"
                if r["train"].get("read_far_weight")
                else ""
            )
        )
        unaligned_rows = "\n".join(
            f"| {name} | {s['student_unaligned']['abs_rel']:.3f} | {s['student_unaligned']['delta1']:.3f} | "
            f"{s['student']['abs_rel']:.3f} | {s['student']['frames']} |"
            for name, s in r["eval"].items()
            if "student_unaligned" in s
        )
        unaligned = f"""
Its scale, scored as it is (no alignment: the prediction in 1/m turned into depth, clamped to
0.1-30 m), beside the aligned AbsRel above:

| arena | AbsRel as it is | delta1 as it is | AbsRel aligned | frames |
|---|---|---|---|---|
{unaligned_rows}
{_near_table(r["eval"])}"""
        scale_limit = (
            "- Metric only in the simulator: the scale is learnt from one camera's intrinsics and height "
            "and from the arenas' sizes; another camera, height or building shifts it."
        )
    else:
        output = "relative inverse depth (near = large, positive, arbitrary scale and shift)"
        view = (
            f'`kind = "inverse"`, `span_min = {r["span_min"]:.4g}` (the metric minimum span of 0.05 1/m '
            "carried into the output's units by the median alignment scale)"
        )
        loss = (
            "scale-and-shift-invariant L1 in inverse depth (MiDaS normalisation: median and mean "
            f"absolute deviation per frame) + {r['train']['grad_weight']} x multi-scale gradient matching"
        )
        unaligned = ""
        scale_limit = (
            "- Relative depth only: the scale and shift of each frame are unknown (the view contract\n"
            "  normalises them away)."
        )
    em = r.get("error_model", {})
    fit = em.get("fit", {})
    est = em.get("estimator", {})
    lat, data, tr, wall = r["latency_ms"], r["data"], r["train"], r["wall_s"]
    pilot = (
        f"\n  And {data['pilot_frames']} frames from the pilot's own flights (`gcs.depth.onpolicy`: the"
        f"\n  shipped policy and reflex flying meta layouts with corridors from seed {data['pilot_seed']},"
        "\n  every decision's frame, the simulator's true depth as the target)."
        if data.get("pilot_frames")
        else ""
    )
    init = f"\n- Fine-tuned from `{data['init']}`." if data.get("init") else ""
    rw, rh = data["render_wh"]
    nan = float("nan")
    noise, corr = fit.get("noise_std", nan), fit.get("noise_corr_px", nan)
    shift_med, lg_med = fit.get("shift_median", nan), fit.get("log_gamma_median", nan)
    if est.get("output") == "metric":
        bias = (
            f"Its bias is applied too (a metric student's scale and offset mean something): log scale "
            f"median {fit.get('log_scale_median', nan):+.3f}, shift median {shift_med:+.3f}; the env "
            "makes its views from the estimate in metres, so version 2 of the view trains on it "
            '(`randomisation: {"base": "train", "estimator": "models/student/metric_error_model.json"}`).'
        )
    else:
        bias = (
            f"Measured, not applied: the median shift {shift_med:+.3f} (the env's shift draws are zero-mean)."
        )
    cached = ""
    if data.get("cached"):
        cached = f" (frames reused from --cache; {data['cached']})"
    text = f"""# {"Metric student" if metric else "Student"} depth network (`models/student/{out_name}`)

**It knows only the simulator.** It was trained on pybullet/TinyRenderer frames of the `meta`
arenas and has never seen a real image: real flight wants Depth Anything (`--depth depth-anything`)
or a student distilled from it on your own frames (`python -m gcs depth-distill`). Use this file
for simulator work, CI and as a CPU-fast starting point for distillation.

## What it is
- A small CNN (encoder of 5 stride-2 stages, U-Net decoder), {r["params"]:,} parameters,
  {r["file_kb"]:.0f} KB. Input: the camera frame squashed to {r["input_hw"][1]}x{r["input_hw"][0]}
  (area resize, ImageNet mean/std); output: {output} at {r["input_hw"][1] // 2}x{r["input_hw"][0] // 2}.
- For the view contract: {view}.
- Latency (this machine, {r["threads"]} torch thread(s), 320x240 frame, preprocessing included):
  p50 {lat["p50"]:.2f} ms, p99 {lat["p99"]:.2f} ms (`python bench/depth.py` for the full table).

## Data
- Training: {data.get("random_frames", data["train_frames"])} frames from the simulator's `meta` arenas
  (procedural rooms, doors, clutter; a new layout every {r["data"]["layout_every"]} episodes; random
  tints, materials and lights), reached through `gymnasium.make("sim:MavNav-v0", arena="meta", ...)` and
  `env.unwrapped.render_rgbd({rw}, {rh})`: random start poses, then
  random grid actions (so near walls and collisions are represented).{pilot} Each frame passes the
  camera pipeline's JPEG round trip (quality 85) and is squashed to the network input.{init}
- Targets: metric z-depth -> inverse depth (1/m), area-averaged to the output resolution;
  depth beyond 30 m is masked out.
- Augmentation: horizontal flips; gain, contrast, colour, gamma, grey, noise, blur.
- Held-out evaluation: {r["data"]["eval_frames"]} frames from each of the `hallway`, `testbed` and `warehouse`
  arenas (never trained on) and from unseen `meta` layouts, in their default appearance.

## Training
- Command: `{r["command"]}`
- Loss: {loss}.
- AdamW, peak lr {tr["lr"]}, batch {tr["batch"]}, seed {tr["seed"]}: linear warm-up, then cosine
  decay over {schedule} ({r["train_steps"]} steps done).
- Wall time: {wall["total"] / 60:.1f} min in all (data {wall["data"] / 60:.1f} min{cached},
  training {wall["train"] / 60:.1f} min, evaluation {wall["eval"] / 60:.1f} min) on {r["machine"]},
  {r["threads"]} torch thread(s), shared with other work at the time.

## Accuracy (held-out arenas, standard protocol)
Per frame: least-squares scale and shift of the prediction to the true inverse depth, back to
depth (clamped to 0.1-30 m), then AbsRel (lower is better) and delta<1.25 (higher is better),
averaged over frames. Baseline "prior": one constant map, the mean of the normalised training
targets (it knows the floor is near at the bottom and the middle is far), aligned the same way.

| arena | student AbsRel | student delta1 | prior AbsRel | prior delta1 | frames |
|---|---|---|---|---|---|
{rows}
{unaligned}
## Estimator-error model for the simulator (`{em_name}.json`; details: `{em_name}_fit.json`)
Fitted from this student's errors on the held-out frames ({fit.get("frames", 0)} frames, at the env's render
size): `{est}`. The env applies all of it: blur, scale, shift, gamma about its median
(log gamma median {lg_med:+.3f}) and spatially correlated residual noise (noise_std {noise:.3f} of the
view's range, correlation length {corr:.1f} px). {bias}

## For real flight: distil Depth Anything on your own frames
```
python -m gcs record --out flight1.mcap --duration 300          # fly (or walk) the building
python -m gcs depth-distill --teacher depth-anything --depth-model /path/to/Depth-Anything-V2-Small-hf \\
    --depth-size 252 flight1.mcap --out models/student/distilled.safetensors
python -m gcs fly --depth student --depth-model models/student/distilled.safetensors ...
```
The distilled file carries its own provenance and span; it starts from these weights.{distil_note}

## Limits
- Simulator only (see the top). Textures, lights and geometry are TinyRenderer's and the
  arenas' boxes: no reflections, no real sensor noise, no motion blur, no people.
{scale_limit}
- Worst case seen: a close, nearly textureless wall filling the frame at an angle (the slope is
  guessed, not seen); the testbed's large open hall (depth to 20 m) is its weakest arena.
"""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
