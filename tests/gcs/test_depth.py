"""Depth backends through their real loading code: student, Depth Anything (tiny), ONNX, sim-truth."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from gcs.depth import BACKENDS, DepthBackend, DepthInputError, DepthModelError, make_backend
from gcs.depth.student import (
    DEFAULT_STUDENT,
    StudentMeta,
    StudentNet,
    fold_batchnorm,
    load_student,
    save_student,
)
from shared.view import VIEW_SIZE, depth_to_view
from tests.conftest import reliable_publisher

RNG = np.random.default_rng(0)
FRAME = RNG.integers(0, 256, (240, 320, 3), dtype=np.uint8)


def check_view(backend: DepthBackend, rgb: np.ndarray = FRAME) -> np.ndarray:
    raw = backend.estimate(rgb)
    assert raw.ndim == 2 and raw.dtype == np.float32 and np.isfinite(raw).all()
    view = depth_to_view(raw, backend.kind, backend.span_min)
    assert view.shape == (VIEW_SIZE, VIEW_SIZE) and view.dtype == np.float32
    assert view.min() >= 0.0 and view.max() <= 1.0
    assert backend.span_min > 0 and backend.kind in ("inverse", "metric")
    return raw


def test_unknown_backend() -> None:
    with pytest.raises(ValueError, match="unknown depth backend"):
        make_backend("midas")


# ------------------------------------------------------------------ student


@pytest.fixture(scope="module")
def random_student(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    net = StudentNet()
    # Non-trivial BatchNorm statistics, so folding is really exercised.
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            assert m.running_mean is not None and m.running_var is not None
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    path = tmp_path_factory.mktemp("student") / "student.safetensors"
    save_student(path, net.eval(), StudentMeta(net.config, span_min=0.01, provenance={"test": True}))
    return path


def test_shipped_student_loads_and_runs() -> None:
    assert DEFAULT_STUDENT.is_file(), f"the shipped student {DEFAULT_STUDENT} is missing"
    assert DEFAULT_STUDENT.stat().st_size < 8 * 1024 * 1024
    b = make_backend("student")
    assert b.name == "student" and b.kind == "inverse" and not b.diagnosis_only
    raw = check_view(b)
    assert (raw > 0).all()
    _, meta = load_student(DEFAULT_STUDENT)
    assert "simulator" in meta.provenance["trained_on"]


def test_student_file_round_trip(random_student: Path) -> None:
    b = make_backend("student", random_student)
    raw = check_view(b)
    assert raw.shape == (48, 64)
    assert b.span_min == pytest.approx(0.01)
    # Folding BatchNorm into the convolutions changes nothing but speed.
    net, _ = load_student(random_student)
    x = torch.from_numpy(np.ascontiguousarray(RNG.standard_normal((1, 3, 96, 128), dtype=np.float32)))
    with torch.inference_mode():
        ref = net(x)
        got = fold_batchnorm(net)(x)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def metric_student(random_student: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same weights, the file saying its output is inverse depth in 1/m."""
    net, _ = load_student(random_student)
    path = tmp_path_factory.mktemp("metric") / "metric.safetensors"
    save_student(path, net, StudentMeta(net.config, span_min=0.05, provenance={}, output="metric"))
    return path


def test_metric_student_gives_metres_and_flies_view_version_2(
    random_student: Path, metric_student: Path
) -> None:
    from shared.view import FAR_REF_CONTRACT, ViewContractError, check_view_source

    rel, met = make_backend("student", random_student), make_backend("student", metric_student)
    assert rel.kind == "inverse" and met.kind == "metric"
    raw = check_view(met)
    # The same network: metres are the reciprocal of its 1/m output.
    np.testing.assert_allclose(raw, 1.0 / rel.estimate(FRAME), rtol=1e-5)
    ort = make_backend("student", metric_student, engine="onnxruntime", threads=1)
    assert ort.kind == "metric"
    np.testing.assert_allclose(ort.estimate(FRAME), raw, rtol=1e-3)
    check_view_source(FAR_REF_CONTRACT, met.kind)
    with pytest.raises(ViewContractError, match="needs metric depth"):
        check_view_source(FAR_REF_CONTRACT, rel.kind)
    v2 = depth_to_view(raw, met.kind, met.span_min, contract=FAR_REF_CONTRACT)
    assert v2.shape == (VIEW_SIZE, VIEW_SIZE)


def test_student_output_is_read_and_checked() -> None:
    import json as _json

    meta = StudentMeta(output="metric")
    assert StudentMeta.from_json(meta.to_json()).output == "metric"
    # Files written before the field: relative.
    old = _json.loads(meta.to_json())
    del old["output"]
    assert StudentMeta.from_json(_json.dumps(old)).output == "inverse"
    with pytest.raises(ValueError, match="output must be"):
        StudentMeta(output="disparity")  # type: ignore[arg-type]


def test_student_onnxruntime_engine(random_student: Path) -> None:
    ref = make_backend("student", random_student).estimate(FRAME)
    ort_backend = make_backend("student", random_student, engine="onnxruntime", threads=1)
    np.testing.assert_allclose(check_view(ort_backend), ref, rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="engine"):
        make_backend("student", random_student, engine="tensorrt")


def test_student_env_var(random_student: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAVNAV_STUDENT_MODEL", str(random_student))
    assert make_backend("student").path == random_student  # type: ignore[attr-defined]


def test_student_missing_and_bad_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(DepthModelError) as e:
        make_backend("student", missing)
    assert str(missing) in str(e.value) and ".safetensors" in str(e.value)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a safetensors file")
    with pytest.raises(DepthModelError, match="readable"):
        make_backend("student", garbage)
    from safetensors.torch import save_file

    bare = tmp_path / "bare.safetensors"
    save_file({k: v.contiguous() for k, v in StudentNet().state_dict().items()}, str(bare))
    with pytest.raises(DepthModelError, match="mavnav_student"):
        make_backend("student", bare)


def test_student_rejects_bad_frames(random_student: Path) -> None:
    b = make_backend("student", random_student)
    for bad in (FRAME.astype(np.float32), FRAME[:, :, 0], FRAME[:4, :4], FRAME[:, :, :2]):
        with pytest.raises(DepthInputError):
            b.estimate(bad)


# ------------------------------------------------------------------ sim-truth


def test_sim_truth_fed_by_the_pilot() -> None:
    from gcs.depth.sim_truth import SimTruthBackend, TruthUnavailableError

    b = make_backend("sim-truth")
    assert isinstance(b, SimTruthBackend)
    assert b.diagnosis_only and b.kind == "metric"
    with pytest.raises(TruthUnavailableError):
        b.estimate(FRAME)
    depth = np.full((96, 128), 4.0, np.float32)
    depth[:, :40] = 1.0
    b.set_truth(depth)
    raw = check_view(b)
    assert np.array_equal(raw, depth)
    with pytest.raises(ValueError):
        b.set_truth(np.zeros(5, np.float32))
    stale = make_backend("sim-truth", max_age_s=0.0)
    assert isinstance(stale, SimTruthBackend)
    stale.set_truth(depth)
    with pytest.raises(TruthUnavailableError, match="older"):
        stale.estimate(FRAME)


def test_truth_payload_formats() -> None:
    from gcs.depth.sim_truth import TruthDepthError, decode_truth_depth, decode_truth_sample
    from shared.truth_depth import encode_truth_depth

    depth = RNG.uniform(0.5, 9.0, (24, 32)).astype(np.float32)
    buf = io.BytesIO()
    np.save(buf, depth.astype(np.float16))
    np.testing.assert_allclose(decode_truth_depth(buf.getvalue()), depth, rtol=1e-3)
    # What the simulator publishes (shared.truth_depth), read back exactly (float32) or to fp16.
    payload, att = encode_truth_depth(depth, seq=7, stamp_ns=1, dtype="float32")
    np.testing.assert_array_equal(decode_truth_depth(payload, att), depth)
    assert decode_truth_sample(payload, att)[1] == 7
    payload16, att16 = encode_truth_depth(depth, seq=8, stamp_ns=1)
    assert len(payload16) == 24 * 32 * 2
    np.testing.assert_allclose(decode_truth_depth(payload16, att16), depth, rtol=1e-3)
    with pytest.raises(TruthDepthError, match="header"):
        decode_truth_depth(depth.tobytes())
    with pytest.raises(TruthDepthError, match="its header says 32x24"):
        decode_truth_depth(payload[:-4], att)
    for head in (
        {"width": 32, "height": 24, "dtype": "float64"},
        {"width": 32, "height": 24, "dtype": "uint16"},
    ):
        with pytest.raises(TruthDepthError):  # only the header's own dtypes
            decode_truth_depth(depth.tobytes(), json.dumps(head))


def test_sim_truth_attach_over_zenoh(zenoh_pair: tuple) -> None:
    from shared.keys import Keyspace
    from shared.transport import wait_matching, wait_until

    a, b = zenoh_pair
    keys = Keyspace()
    from gcs.depth.sim_truth import SimTruthBackend

    backend = make_backend("sim-truth")
    assert isinstance(backend, SimTruthBackend)
    backend.attach(b, keys.truth_depth())
    pub = reliable_publisher(a, keys.truth_depth())
    assert wait_matching(pub, 15.0)
    depth = np.linspace(0.5, 8.0, 96 * 128, dtype=np.float32).reshape(96, 128)
    buf = io.BytesIO()
    np.save(buf, depth)
    pub.put(b"garbage")
    # Like the simulator, publish every frame until it is seen (routes may still be settling).
    assert wait_until(lambda: (pub.put(buf.getvalue()), backend.received >= 1)[1], 15.0, poll_s=0.05)
    np.testing.assert_array_equal(backend.estimate(FRAME), depth)
    assert wait_until(lambda: backend.dropped == 1, 5.0)
    # What sim/node.py publishes: raw float16 metres, header attachment with the camera seq.
    half = depth.astype("<f2")
    head = json.dumps(
        {"v": 1, "seq": 42, "stamp_ns": 1, "width": 128, "height": 96, "dtype": "float16", "unit": "m"}
    )
    assert wait_until(
        lambda: (pub.put(half.tobytes(), attachment=head.encode()), backend.seq == 42)[1], 15.0, 0.05
    )
    np.testing.assert_allclose(backend.estimate(FRAME), depth, rtol=1e-3)
    backend.close()
    pub.undeclare()


# ------------------------------------------------------------------ depth-anything


@pytest.fixture(scope="module")
def tiny_da(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from gcs.depth.anything import save_random_model
    from gcs.depth.da_keys import tiny_config_dict

    d = tmp_path_factory.mktemp("da") / "tiny-hf"
    pre = {
        "size": {"height": 70, "width": 70},
        "ensure_multiple_of": 14,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.25, 0.25, 0.25],
        "resample": 3,
    }
    save_random_model(d, tiny_config_dict(), seed=1, preprocessor=pre)
    return d


def test_depth_anything_hf_directory(tiny_da: Path) -> None:
    b = make_backend("depth-anything", tiny_da, bf16=False)
    # Sizes and statistics come from preprocessor_config.json.
    assert b.input_size == 70 and b.pre.mean == (0.5, 0.5, 0.5)  # type: ignore[attr-defined]
    raw = check_view(b)
    assert raw.shape == (70, 98)  # 240x320 -> short side 70, long side 93.3 -> 98 (multiple of 14)
    big = make_backend("depth-anything", tiny_da, input_size=126, bf16=True)
    assert check_view(big).shape == (126, 168)
    with pytest.raises(ValueError, match="multiple of 14"):
        make_backend("depth-anything", tiny_da, input_size=100)


def test_depth_anything_env_var(tiny_da: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAVNAV_DEPTH_MODEL", str(tiny_da))
    assert make_backend("depth-anything", bf16=False).estimate(FRAME).ndim == 2


def test_depth_anything_missing_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MAVNAV_DEPTH_MODEL", raising=False)
    with pytest.raises(DepthModelError, match="MAVNAV_DEPTH_MODEL"):
        make_backend("depth-anything")
    with pytest.raises(DepthModelError) as e:
        make_backend("depth-anything", tmp_path / "no-such-dir")
    assert str(tmp_path / "no-such-dir") in str(e.value) and "config.json" in str(e.value)
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(DepthModelError, match=r"model\.safetensors"):
        make_backend("depth-anything", tmp_path / "half")


def test_depth_anything_strict_loading(tiny_da: Path, tmp_path: Path) -> None:
    from safetensors.torch import load_file, save_file

    from gcs.depth.anything import StrictLoadError

    state = load_file(str(tiny_da / "model.safetensors"))
    for name, edit in (
        ("missing", lambda s: s.pop("head.conv3.bias")),
        ("unexpected", lambda s: s.__setitem__("head.extra.weight", torch.zeros(2))),
    ):
        d = tmp_path / name
        d.mkdir()
        s = dict(state)
        edit(s)
        save_file(s, str(d / "model.safetensors"), metadata={"format": "pt"})
        shutil.copy(tiny_da / "config.json", d)
        with pytest.raises(StrictLoadError, match=name):
            make_backend("depth-anything", d, bf16=False)
    # A bare .safetensors with no config beside it is taken for V2-Small: the tiny one must not load.
    bare = tmp_path / "bare" / "weights.safetensors"
    bare.parent.mkdir()
    shutil.copy(tiny_da / "model.safetensors", bare)
    with pytest.raises(StrictLoadError):
        make_backend("depth-anything", bare, bf16=False)


def test_depth_anything_bare_safetensors_matches_directory(tiny_da: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare.safetensors"
    shutil.copy(tiny_da / "model.safetensors", bare)
    shutil.copy(tiny_da / "config.json", tmp_path / "config.json")
    shutil.copy(tiny_da / "preprocessor_config.json", tmp_path / "preprocessor_config.json")
    a = make_backend("depth-anything", tiny_da, input_size=70, bf16=False).estimate(FRAME)
    b = make_backend("depth-anything", bare, input_size=70, bf16=False).estimate(FRAME)
    np.testing.assert_array_equal(a, b)


def test_original_pth_round_trip(tiny_da: Path, tmp_path: Path) -> None:
    """HF -> original names (qkv fused) -> .pth -> our mapper -> the same model, output for output."""
    from safetensors.torch import load_file

    from gcs.depth.da_keys import KeyMappingError, hf_to_original, original_to_hf

    hf = load_file(str(tiny_da / "model.safetensors"))
    orig = hf_to_original(hf)
    assert "pretrained.blocks.0.attn.qkv.weight" in orig and orig[
        "pretrained.blocks.0.attn.qkv.weight"
    ].shape == (96, 32)
    assert not any(k.startswith(("backbone.", "neck.", "head.")) for k in orig)
    assert "depth_head.scratch.refinenet4.out_conv.weight" in orig
    back = original_to_hf(orig)
    assert set(back) == set(hf) and all(torch.equal(back[k], hf[k]) for k in hf)
    pth = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(orig, pth)
    shutil.copy(tiny_da / "config.json", tmp_path / "config.json")
    shutil.copy(tiny_da / "preprocessor_config.json", tmp_path / "preprocessor_config.json")
    a = make_backend("depth-anything", tiny_da, input_size=70, bf16=False).estimate(FRAME)
    b = make_backend("depth-anything", pth, input_size=70, bf16=False).estimate(FRAME)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(KeyMappingError, match="no mapping"):
        original_to_hf({**orig, "pretrained.blocks.0.attn.rope.freqs": torch.zeros(4)})
    with pytest.raises(KeyMappingError, match="split"):
        original_to_hf({"pretrained.blocks.0.attn.qkv.weight": torch.zeros(4, 4)})


def test_config_inferred_from_original_shapes() -> None:
    from gcs.depth.anything import random_model
    from gcs.depth.da_keys import hf_to_original, infer_config_dict, tiny_config_dict, v2_small_config_dict

    cfg = tiny_config_dict()
    cfg["backbone_config"] = {
        **cfg["backbone_config"],
        "hidden_size": 128,
        "num_attention_heads": 2,
        "intermediate_size": 512,
    }
    cfg["reassemble_hidden_size"] = 128
    sd = {k: v for k, v in random_model(cfg).state_dict().items()}
    # Checkpoint names as save_pretrained writes them (attention.attention.query ...).
    from gcs.depth.da_keys import _QKV

    legacy = {}
    for k, v in sd.items():
        for new, old in zip(("q_proj", "k_proj", "v_proj"), _QKV, strict=True):
            k = k.replace(f"attention.{new}.", f"attention.attention.{old}.")
        legacy[k.replace("attention.o_proj.", "attention.output.dense.")] = v
    got = infer_config_dict(hf_to_original(legacy))
    bb = got["backbone_config"]
    assert (bb["hidden_size"], bb["num_hidden_layers"], bb["num_attention_heads"]) == (128, 4, 2)
    assert got["neck_hidden_sizes"] == cfg["neck_hidden_sizes"] and got["head_hidden_size"] == 8
    assert v2_small_config_dict()["backbone_config"]["out_indices"] == [3, 6, 9, 12]


# ------------------------------------------------------------------ onnx


def test_onnx_export_of_the_student(random_student: Path, tmp_path: Path) -> None:
    from gcs.depth.export import export_onnx

    out = tmp_path / "student.onnx"
    meta = export_onnx("student", random_student, out)
    assert meta["input_hw"] == [96, 128]
    b = make_backend("onnx", out)
    assert b.input_name == "image" and b.kind == "inverse"  # type: ignore[attr-defined]
    assert b.span_min == pytest.approx(0.01)
    raw = check_view(b)
    ref = make_backend("student", random_student).estimate(FRAME)
    np.testing.assert_allclose(raw, ref, rtol=1e-3, atol=1e-4)


def test_onnx_export_of_a_metric_student(metric_student: Path, tmp_path: Path) -> None:
    from gcs.depth.export import export_onnx

    out = tmp_path / "metric.onnx"
    assert export_onnx("student", metric_student, out)["kind"] == "metric"
    b = make_backend("onnx", out)
    assert b.kind == "metric"
    ref = make_backend("student", metric_student).estimate(FRAME)
    np.testing.assert_allclose(check_view(b), ref, rtol=1e-3)


def test_onnx_depth_anything_cli(tiny_da: Path, tmp_path: Path) -> None:
    from gcs.__main__ import main

    out = tmp_path / "da.onnx"
    assert (
        main(
            [
                "depth-export",
                "--depth",
                "depth-anything",
                "--depth-model",
                str(tiny_da),
                "--depth-size",
                "70",
                "--out",
                str(out),
                "--check",
            ]
        )
        == 0
    )
    b = make_backend("onnx", out)
    assert b.input_name == "pixel_values" and b.fixed_hw == (70, 98)  # type: ignore[attr-defined]
    check_view(b)


def test_onnx_third_party_export(tiny_da: Path, tmp_path: Path) -> None:
    """An export with no mavnav metadata and another input name: defaults, name read from the session."""
    import warnings

    from gcs.depth.anything import load_depth_anything
    from gcs.depth.export import _DepthOnly

    model, _ = load_depth_anything(tiny_da)
    out = tmp_path / "third.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _DepthOnly(model),
            (torch.zeros(1, 3, 84, 112),),
            str(out),
            input_names=["image"],
            output_names=["depth"],
            dynamo=False,
        )
    b = make_backend("onnx", out)
    assert b.input_name == "image" and b.meta == {}  # type: ignore[attr-defined]
    assert check_view(b).shape == (84, 112)


def test_onnx_missing_and_bad(tmp_path: Path) -> None:
    with pytest.raises(DepthModelError, match="onnx"):
        make_backend("onnx", tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(DepthModelError, match="valid ONNX"):
        make_backend("onnx", bad)


def test_every_backend_is_covered() -> None:
    assert set(BACKENDS) == {"student", "depth-anything", "onnx", "sim-truth"}
