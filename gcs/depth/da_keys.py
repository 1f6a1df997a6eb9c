"""Depth Anything V2 checkpoints: the original repository's key names <-> Hugging Face's.

The original ``depth_anything_v2_vits.pth`` holds ``pretrained.*`` (a DINOv2 ViT with a fused
``attn.qkv``) and ``depth_head.*`` (DPT head, ``refinenet4`` first). Hugging Face checkpoints use
the names below (``attention.attention.{query,key,value}``, ``attention.output.dense``), which
transformers' ``from_pretrained`` translates to whatever its modules call them in this version
(5.x: ``attention.{q,k,v,o}_proj``). Mapping to the checkpoint names and loading through
``from_pretrained`` keeps us independent of those internal renames.
"""

from __future__ import annotations

import re
from typing import Any

import torch

# Original refinenet{i} -> Hugging Face fusion_stage.layers.{j}: HF fuses from the deepest first.
_REFINENET_TO_FUSION = {1: 3, 2: 2, 3: 1, 4: 0}

_FIXED = {
    "pretrained.cls_token": "backbone.embeddings.cls_token",
    "pretrained.mask_token": "backbone.embeddings.mask_token",
    "pretrained.pos_embed": "backbone.embeddings.position_embeddings",
    "pretrained.patch_embed.proj.weight": "backbone.embeddings.patch_embeddings.projection.weight",
    "pretrained.patch_embed.proj.bias": "backbone.embeddings.patch_embeddings.projection.bias",
    "pretrained.norm.weight": "backbone.layernorm.weight",
    "pretrained.norm.bias": "backbone.layernorm.bias",
    "depth_head.scratch.output_conv1.weight": "head.conv1.weight",
    "depth_head.scratch.output_conv1.bias": "head.conv1.bias",
    "depth_head.scratch.output_conv2.0.weight": "head.conv2.weight",
    "depth_head.scratch.output_conv2.0.bias": "head.conv2.bias",
    "depth_head.scratch.output_conv2.2.weight": "head.conv3.weight",
    "depth_head.scratch.output_conv2.2.bias": "head.conv3.bias",
}
_BLOCK = {
    "ls1.gamma": "layer_scale1.lambda1",
    "ls2.gamma": "layer_scale2.lambda1",
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "mlp.fc1.weight": "mlp.fc1.weight",
    "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight",
    "mlp.fc2.bias": "mlp.fc2.bias",
    "attn.proj.weight": "attention.output.dense.weight",
    "attn.proj.bias": "attention.output.dense.bias",
}
_FUSION = {
    "out_conv": "projection",
    "resConfUnit1.conv1": "residual_layer1.convolution1",
    "resConfUnit1.conv2": "residual_layer1.convolution2",
    "resConfUnit2.conv1": "residual_layer2.convolution1",
    "resConfUnit2.conv2": "residual_layer2.convolution2",
}
_QKV = ("query", "key", "value")


class KeyMappingError(ValueError):
    """A checkpoint with tensors the mapper does not know (or a malformed fused qkv)."""


def _map_one(key: str) -> str | None:
    if key in _FIXED:
        return _FIXED[key]
    m = re.fullmatch(r"pretrained\.blocks\.(\d+)\.(.+)", key)
    if m and m.group(2) in _BLOCK:
        return f"backbone.encoder.layer.{m.group(1)}.{_BLOCK[m.group(2)]}"
    m = re.fullmatch(r"depth_head\.projects\.(\d)\.(weight|bias)", key)
    if m:
        return f"neck.reassemble_stage.layers.{m.group(1)}.projection.{m.group(2)}"
    m = re.fullmatch(r"depth_head\.resize_layers\.([013])\.(weight|bias)", key)
    if m:
        return f"neck.reassemble_stage.layers.{m.group(1)}.resize.{m.group(2)}"
    m = re.fullmatch(r"depth_head\.scratch\.layer([1-4])_rn\.weight", key)
    if m:
        return f"neck.convs.{int(m.group(1)) - 1}.weight"
    m = re.fullmatch(r"depth_head\.scratch\.refinenet([1-4])\.(.+)\.(weight|bias)", key)
    if m and m.group(2) in _FUSION:
        j = _REFINENET_TO_FUSION[int(m.group(1))]
        return f"neck.fusion_stage.layers.{j}.{_FUSION[m.group(2)]}.{m.group(3)}"
    return None


def original_to_hf(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Original Depth Anything V2 state dict -> Hugging Face checkpoint names (fused qkv split).

    Raises :class:`KeyMappingError` listing every tensor it cannot place, never dropping one.
    """
    out: dict[str, torch.Tensor] = {}
    unknown: list[str] = []
    for key, t in state.items():
        m = re.fullmatch(r"pretrained\.blocks\.(\d+)\.attn\.qkv\.(weight|bias)", key)
        if m:
            if t.shape[0] % 3:
                raise KeyMappingError(f"{key}: fused qkv of shape {tuple(t.shape)} does not split in 3")
            for name, part in zip(_QKV, t.chunk(3, dim=0), strict=True):
                out[f"backbone.encoder.layer.{m.group(1)}.attention.attention.{name}.{m.group(2)}"] = (
                    part.clone()
                )
            continue
        new = _map_one(key)
        if new is None:
            unknown.append(key)
        else:
            out[new] = t
    if unknown:
        raise KeyMappingError(
            f"{len(unknown)} tensors of the checkpoint have no mapping: {sorted(unknown)[:10]}"
        )
    return out


def hf_to_original(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The inverse of :func:`original_to_hf` (Hugging Face checkpoint names -> original; qkv fused)."""
    others: list[str] = []
    qkv: dict[tuple[str, str], dict[str, torch.Tensor]] = {}
    for key, t in state.items():
        m = re.fullmatch(
            r"backbone\.encoder\.layer\.(\d+)\.attention\.attention\.(query|key|value)\.(weight|bias)", key
        )
        if m:
            qkv.setdefault((m.group(1), m.group(3)), {})[m.group(2)] = t
        else:
            others.append(key)
    out: dict[str, torch.Tensor] = {}
    unknown: list[str] = []
    for key in others:
        orig = next((o for o in _candidates(key) if _map_one(o) == key), None)
        if orig is None:
            unknown.append(key)
        else:
            out[orig] = state[key]
    if unknown:
        raise KeyMappingError(f"{len(unknown)} tensors have no original name: {sorted(unknown)[:10]}")
    for (layer, kind), parts in qkv.items():
        if set(parts) != set(_QKV):
            raise KeyMappingError(f"layer {layer} {kind}: query/key/value incomplete ({sorted(parts)})")
        out[f"pretrained.blocks.{layer}.attn.qkv.{kind}"] = torch.cat([parts[n] for n in _QKV], dim=0)
    return out


def _candidates(hf_key: str) -> list[str]:
    """Original names that could map to ``hf_key`` (checked against :func:`_map_one`)."""
    out = [k for k, v in _FIXED.items() if v == hf_key]
    m = re.fullmatch(r"backbone\.encoder\.layer\.(\d+)\.(.+)", hf_key)
    if m:
        out += [f"pretrained.blocks.{m.group(1)}.{k}" for k, v in _BLOCK.items() if v == m.group(2)]
    m = re.fullmatch(r"neck\.reassemble_stage\.layers\.(\d)\.(projection|resize)\.(weight|bias)", hf_key)
    if m:
        part = "projects" if m.group(2) == "projection" else "resize_layers"
        out.append(f"depth_head.{part}.{m.group(1)}.{m.group(3)}")
    m = re.fullmatch(r"neck\.convs\.(\d)\.weight", hf_key)
    if m:
        out.append(f"depth_head.scratch.layer{int(m.group(1)) + 1}_rn.weight")
    m = re.fullmatch(r"neck\.fusion_stage\.layers\.(\d)\.(.+)\.(weight|bias)", hf_key)
    if m:
        i = {v: k for k, v in _REFINENET_TO_FUSION.items()}.get(int(m.group(1)))
        out += [
            f"depth_head.scratch.refinenet{i}.{k}.{m.group(3)}" for k, v in _FUSION.items() if v == m.group(2)
        ]
    return out


def infer_config_dict(state: dict[str, torch.Tensor]) -> dict[str, Any]:
    """A Depth Anything V2 ``config.json`` body read off an original state dict's shapes.

    The head count is not in the shapes: ViT-S/B/L/G use 64-dimensional heads, assumed here (put
    a ``config.json`` beside a checkpoint of any other shape).
    """
    hidden = int(state["pretrained.cls_token"].shape[-1])
    layers = 1 + max(int(k.split(".")[2]) for k in state if k.startswith("pretrained.blocks."))
    inter = int(state["pretrained.blocks.0.mlp.fc1.weight"].shape[0])
    patch = int(state["pretrained.patch_embed.proj.weight"].shape[-1])
    n_pos = int(state["pretrained.pos_embed"].shape[1]) - 1
    image_size = round(n_pos**0.5) * patch
    # Depth Anything V2's intermediate layers (1-based stages): vits/vitb [3,6,9,12], vitl
    # [5,12,18,24], vitg [10,20,30,40]; other depths get four evenly spaced stages.
    out_indices = {12: [3, 6, 9, 12], 24: [5, 12, 18, 24], 40: [10, 20, 30, 40]}.get(
        layers, [max(1, layers * k // 4) for k in (1, 2, 3, 4)]
    )
    neck = [int(state[f"depth_head.projects.{i}.weight"].shape[0]) for i in range(4)]
    fusion = int(state["depth_head.scratch.layer1_rn.weight"].shape[0])
    head = int(state["depth_head.scratch.output_conv2.0.weight"].shape[0])
    return {
        "model_type": "depth_anything",
        "architectures": ["DepthAnythingForDepthEstimation"],
        "backbone_config": {
            "model_type": "dinov2",
            "hidden_size": hidden,
            "num_hidden_layers": layers,
            "num_attention_heads": max(1, hidden // 64),
            "intermediate_size": inter,
            "mlp_ratio": inter // hidden,
            "patch_size": patch,
            "image_size": image_size,
            "out_indices": out_indices,
            "apply_layernorm": True,
            "reshape_hidden_states": False,
        },
        "patch_size": patch,
        "reassemble_hidden_size": hidden,
        "neck_hidden_sizes": neck,
        "fusion_hidden_size": fusion,
        "head_hidden_size": head,
        "depth_estimation_type": "relative",
    }


def v2_small_config_dict() -> dict[str, Any]:
    """Depth Anything V2 Small's architecture (hidden 384, 12 layers, 6 heads, neck 48..384, fusion 64)."""
    return {
        "model_type": "depth_anything",
        "architectures": ["DepthAnythingForDepthEstimation"],
        "backbone_config": {
            "model_type": "dinov2",
            "hidden_size": 384,
            "num_hidden_layers": 12,
            "num_attention_heads": 6,
            "intermediate_size": 1536,
            "mlp_ratio": 4,
            "patch_size": 14,
            "image_size": 518,
            "out_indices": [3, 6, 9, 12],
            "apply_layernorm": True,
            "reshape_hidden_states": False,
        },
        "patch_size": 14,
        "reassemble_hidden_size": 384,
        "neck_hidden_sizes": [48, 96, 192, 384],
        "fusion_hidden_size": 64,
        "head_hidden_size": 32,
        "depth_estimation_type": "relative",
    }


def tiny_config_dict() -> dict[str, Any]:
    """A tiny Depth Anything (hidden 32, 4 layers, 2 heads): real code paths in tests, ~20 ms a frame."""
    return {
        "model_type": "depth_anything",
        "architectures": ["DepthAnythingForDepthEstimation"],
        "backbone_config": {
            "model_type": "dinov2",
            "hidden_size": 32,
            "num_hidden_layers": 4,
            "num_attention_heads": 2,
            "intermediate_size": 128,
            "mlp_ratio": 4,
            "patch_size": 14,
            "image_size": 518,
            "out_indices": [1, 2, 3, 4],
            "apply_layernorm": True,
            "reshape_hidden_states": False,
        },
        "patch_size": 14,
        "reassemble_hidden_size": 32,
        "neck_hidden_sizes": [8, 16, 32, 64],
        "fusion_hidden_size": 16,
        "head_hidden_size": 8,
        "depth_estimation_type": "relative",
    }
