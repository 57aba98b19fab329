"""Recover a training checkpoint from an exported model, so that a shipped ONNX file can seed
``python -m stageact.train --init-from`` on a machine that never had its training run.

    python -m stageact.import_onnx --model policy/models/stageact_door.onnx \\
        --out stageact-data/train/stageact-shipped/checkpoint.pt

Training checkpoints live under the ignored ``stageact-data/`` and do not travel with the
repository; the shipped models do. The exporter (``export.py``, TorchScript, constant folding) keeps
the parameter names of biases, LayerNorms and the small ``Gemm`` projections, transposes every
other linear layer's weight into an anonymous ``MatMul`` initializer, and folds each backbone
batch norm into the convolution before it. This module undoes that from the graph itself:

* a ``MatMul`` weight belongs to the linear layer whose named bias the ``Add`` after it adds;
* the learned positional slots and queries are the anonymous ``Add`` / ``Expand`` constants of
  their shapes;
* a folded convolution gets the fused weight and bias, and its batch norm becomes the identity
  plus that bias (``running_var`` 1 - eps, ``running_mean`` 0, ``weight`` 1). The checkpoint says
  ``frozen_batch_norm``: the trainer then keeps those batch norms in eval mode (the running
  statistics are already inside the weights; batch statistics would change the function), as
  ACT's own backbone does with ``FrozenBatchNorm2d``.

The training-only CVAE encoder is not in an export; it starts fresh, with its output layer zero
(the posterior starts at N(0, I), where a trained one sits under ACT's KL weight). The
normalisation comes from the file's ``stageact.norm.*`` metadata, the configuration from its
shapes and ``stageact.*`` metadata. Before it writes anything, the rebuilt PyTorch model is run
against onnxruntime on random inputs: a mismatch is an error naming the largest difference.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from .contract import Norm
from .model import Config, CVAEEncoder, StageACT


class NotAnExport(ValueError):
    """The file is not an export of this project's network (says what was expected)."""


def _props(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _backbone_convs(model: onnx.ModelProto, inits: dict[str, np.ndarray], path: Path) -> list[onnx.NodeProto]:
    """The backbone's convolutions of the first observation and view, in order: the graph runs the
    shared backbone once per frame, the later passes reading ``Identity`` copies of the weights."""
    convs = []
    for node in model.graph.node:
        if node.op_type != "Conv" or node.input[1] == "input_proj.weight":
            continue
        if node.input[1] not in inits:
            break  # the next pass of the same backbone
        convs.append(node)
    if not convs:
        raise NotAnExport(f"{path}: no backbone convolution with its weights as initializers")
    return convs


def _config(model: onnx.ModelProto, inits: dict[str, np.ndarray], convs: list[onnx.NodeProto], path: Path) -> Config:
    props = _props(model)
    for key in ("stageact.image", "stageact.num_stages", "stageact.chunk_size", "stageact.state_dim",
                "stageact.action_dim"):
        if key not in props:
            raise NotAnExport(f"{path}: metadata {key} missing: not a StageACT contract export")
    image = json.loads(props["stageact.image"])
    views = image.get("views", ["head"])
    history = int(props.get("stageact.history", "1"))
    w_in = inits.get("input_proj.weight")
    if w_in is None:
        raise NotAnExport(f"{path}: initializer input_proj.weight missing: not this project's network")
    d_model = int(w_in.shape[0])
    channels = [int(inits[n.input[1]].shape[0]) for n in convs]
    ff = inits.get("encoder.0.ff1.bias")
    n_enc = len({k.split(".")[1] for k in inits if k.startswith("encoder.")})
    return Config(
        height=int(image["height"]),
        width=int(image["width"]),
        state_dim=int(props["stageact.state_dim"]),
        action_dim=int(props["stageact.action_dim"]),
        num_stages=int(props["stageact.num_stages"]),
        chunk_size=int(props["stageact.chunk_size"]),
        d_model=d_model,
        n_heads=d_model // 64 if d_model % 64 == 0 else 2,
        n_encoder_layers=n_enc,
        dim_feedforward=int(ff.shape[0]) if ff is not None else 256,
        backbone_channels=channels,
        history=history,
        views=list(views),
        keypoint_token="keypoint_pos" in inits,
    )


def _norms(props: dict[str, str]) -> dict:
    out = {}
    for key in ("qpos", "stage", "action"):
        raw = json.loads(props[f"stageact.norm.{key}"])
        out[key] = asdict(Norm(mode=raw["mode"], mean=raw.get("mean"), std=raw.get("std"), min=raw.get("min"),
                               max=raw.get("max"), eps=raw.get("eps", 0.0)))
    image = json.loads(props["stageact.image"])
    out["image_mean"], out["image_std"] = image["mean"], image["std"]
    return out


def policy_state(model: onnx.ModelProto, path: Path) -> tuple[Config, dict[str, torch.Tensor]]:
    """The configuration and the policy's ``state_dict`` recovered from an export."""
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    convs = _backbone_convs(model, inits, path)
    cfg = _config(model, inits, convs, path)
    policy = StageACT(cfg)
    expected = policy.state_dict()
    out: dict[str, torch.Tensor] = {}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    # Named parameters are taken as they are.
    for name, value in inits.items():
        if name in expected:
            out[name] = torch.from_numpy(np.array(value))
    # MatMul weights: the layer whose named bias is added to the product.
    for node in model.graph.node:
        if node.op_type != "MatMul" or node.input[1] not in inits or node.input[1] in expected:
            continue
        adds = [c for c in consumers.get(node.output[0], []) if c.op_type == "Add"]
        biases = [i for c in adds for i in c.input if i.endswith(".bias") and i in inits]
        if len(biases) != 1:
            raise NotAnExport(f"{path}: MatMul {node.name or node.output[0]}: expected one named bias added after it, "
                               f"found {biases}")
        layer = biases[0][: -len(".bias")]
        out[f"{layer}.weight"] = torch.from_numpy(np.array(inits[node.input[1]]).T.copy())
    # Anonymous learned tables, by their shapes: the 1-D positional slots and the queries.
    n_1d = 3 if cfg.num_stages > 0 else 2
    for name, value in inits.items():
        if name in expected or not name.startswith("onnx::"):
            continue
        if name.startswith("onnx::Add_") and value.shape == (1, n_1d, cfg.d_model):
            out["pos_1d.weight"] = torch.from_numpy(value[0].copy())
        elif name.startswith("onnx::Expand_") and value.shape == (1, cfg.chunk_size, cfg.d_model):
            out["query_embed.weight"] = torch.from_numpy(value[0].copy())
    # Backbone: conv + batch norm folded into one conv with a bias.
    eps = 1e-5
    for i, node in enumerate(convs):
        conv, bn = f"backbone.body.{3 * i}", f"backbone.body.{3 * i + 1}"
        w = inits[node.input[1]]
        b = inits[node.input[2]] if len(node.input) > 2 else np.zeros(w.shape[0], np.float32)
        out[f"{conv}.weight"] = torch.from_numpy(np.array(w))
        c = w.shape[0]
        out[f"{bn}.weight"] = torch.ones(c)
        out[f"{bn}.bias"] = torch.from_numpy(np.array(b))
        out[f"{bn}.running_mean"] = torch.zeros(c)
        out[f"{bn}.running_var"] = torch.full((c,), 1.0 - eps)
        out[f"{bn}.num_batches_tracked"] = torch.tensor(0)
    missing = sorted(set(expected) - set(out))
    if missing:
        raise NotAnExport(f"{path}: no initializer found for {missing}")
    for name, value in out.items():
        if tuple(value.shape) != tuple(expected[name].shape):
            raise NotAnExport(f"{path}: {name}: expected shape {list(expected[name].shape)}, found {list(value.shape)}")
    return cfg, out


def check_against_onnxruntime(policy: StageACT, cfg: Config, path: Path, seed: int = 0, cases: int = 3) -> float:
    """The largest |PyTorch - onnxruntime| over a few random inputs (model space)."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(seed)
    worst = 0.0
    k = cfg.history
    views = len(cfg.views)
    for _ in range(cases):
        shape = [1] + ([k] if k > 1 else []) + ([views] if views > 1 else []) + [3, cfg.height, cfg.width]
        image = torch.randn(*shape, generator=g)
        qpos = torch.randn(*([1, k, cfg.state_dim] if k > 1 else [1, cfg.state_dim]), generator=g)
        feeds = {"image": image.numpy(), "qpos": qpos.numpy()}
        args = [image, qpos]
        if cfg.num_stages > 0:
            stage = torch.zeros(1, cfg.num_stages)
            stage[0, int(torch.randint(cfg.num_stages, (1,), generator=g))] = 1.0
            feeds["stage"] = stage.numpy()
            args.append(stage)
        with torch.no_grad():
            ours = policy(*args).numpy()
        theirs = session.run(None, feeds)[0]
        worst = max(worst, float(np.abs(ours - theirs).max()))
    return worst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m stageact.import_onnx", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="an ONNX file exported by stageact.export")
    p.add_argument("--out", type=Path, required=True, help="the checkpoint to write (for --init-from)")
    p.add_argument("--tolerance", type=float, default=1e-4, help="largest |PyTorch - onnxruntime| allowed")
    args = p.parse_args(argv)
    try:
        model = onnx.load(str(args.model))
    except Exception as e:  # a missing file, or bytes that are not an ONNX model
        print(f"error: {args.model}: not readable as an ONNX model: {e}", file=sys.stderr)
        return 2
    try:
        cfg, state = policy_state(model, args.model)
    except NotAnExport as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    policy = StageACT(cfg)
    policy.load_state_dict(state)
    policy.eval()
    worst = check_against_onnxruntime(policy, cfg, args.model)
    if not worst <= args.tolerance:
        print(f"error: {args.model}: the rebuilt model differs from onnxruntime by {worst:.3g} (allowed "
              f"{args.tolerance:g})", file=sys.stderr)
        return 1
    props = _props(model)
    training = json.loads(props.get("stageact.training", "{}"))
    kind = training.get("kind") or ("stageact" if cfg.num_stages > 0 else "act-history" if cfg.history > 1 else "act")
    torch.manual_seed(0)
    cvae = CVAEEncoder(cfg)
    torch.nn.init.zeros_(cvae.out.weight)
    torch.nn.init.zeros_(cvae.out.bias)
    model_state = {f"policy.{k}": v for k, v in state.items()}
    model_state.update({f"cvae.{k}": v for k, v in cvae.state_dict().items()})
    meta = {
        "kind": kind,
        "config": asdict(cfg),
        "stats": _norms(props),
        "frozen_batch_norm": True,
        "imported_from": {"model": str(args.model), "training": training, "max_abs_diff": worst},
        "args": training.get("args", {}),
        "data": training.get("data", {}),
        "seconds": 0.0,
        "history": [],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"step": int(training.get("steps", 0)), "model": model_state, "meta": meta}, args.out)
    print(f"{args.out}: {kind} {cfg.height}x{cfg.width}, {sum(v.numel() for v in state.values())} values; "
          f"PyTorch against onnxruntime: max |diff| {worst:.2e}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
