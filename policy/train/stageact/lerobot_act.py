"""A LeRobot ``ACTPolicy`` checkpoint → the console's ONNX contract, checked against LeRobot.

    python -m stageact.lerobot_act export --checkpoint outputs/train/act_door/checkpoints/last/pretrained_model \\
        --out policy/models/lerobot_act_door.onnx
    python -m stageact.lerobot_act random --out DIR [--size tiny|full]   # a randomly initialised checkpoint

``export`` reads the checkpoint directory as ``lerobot-train`` writes it — ``config.json``,
``model.safetensors`` and the pre-/post-processor pipelines with their normalisation statistics
(``policy_preprocessor.json``, ``policy_postprocessor.json`` and their ``.safetensors``) — through
LeRobot's own classes (``PreTrainedConfig``, ``ACTPolicy.from_pretrained`` with every weight
required, ``PolicyProcessorPipeline.from_pretrained``), and writes:

- the ONNX graph of LeRobot's ``ACT`` model with the contract's inputs: ``image`` [1, 3, H, W]
  (normalised), ``qpos`` [1, S] (normalised) and, for a stage-conditioned policy (one whose
  ``observation.environment_state`` is the stage, 5 values), ``stage`` [1, 5]; output ``actions``
  [1, chunk, A] (normalised). The latent is zero, as LeRobot infers.
- the contract's ``stageact.*`` metadata: names (the contract's for 29/32 values, else
  ``--state-names``/``--action-names``), the image size of the policy's camera, and the
  normalisation the processors apply — LeRobot's ``MEAN_STD`` (``(x − mean)/(std + eps)``, inverse
  ``x·std + mean``), ``MIN_MAX`` (a zero range replaced by eps) and ``IDENTITY`` are the contract's
  ``mean_std``, ``min_max`` and ``identity``; its quantile modes have no counterpart and are refused.
- ``<stem>.golden.json`` + PNG frames: random raw inputs and **LeRobot's own** raw chunk for them
  (pre-processor → ``predict_action_chunk`` → post-processor); ``select_action``'s first action is
  checked to be that chunk's first row. onnxruntime on the exported file with the contract's
  normalisation must agree within 1e-4 before anything is written; ``policy/tests/golden.rs``
  holds tract to the same on the committed small one.

One camera only (the contract's head camera); the VAE encoder is not exported (inference does not
use it). ``random`` makes a randomly initialised checkpoint with random statistics to test with:
``tiny`` (the committed golden fixture: LeRobot's ACT with a small ResNet-shaped backbone,
``resnet_tiny_stageact``, registered below since torchvision's smallest ResNet alone is 45 MB) or
``full`` (LeRobot's defaults: ResNet-18, 480×640, d_model 512 — 52 M parameters, for timing).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn

from .contract import ACTION_NAMES, STAGE_NAMES, STATE_NAMES, Norm

OPSET = 17
STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
ACTION_KEY = "action"


class ExportError(Exception):
    """A checkpoint this exporter cannot put in the contract, with why."""


# ---------------------------------------------------------------------------------------------
# A small ResNet-shaped backbone for the committed fixture.


class _TinyResNet(nn.Module):
    """The layout ACT takes from a torchvision ResNet (``conv1`` … ``layer4``, ``fc.in_features``)
    at a fraction of the width: 8–32 channels, one conv per stage, stride 32 overall."""

    def __init__(self, replace_stride_with_dilation=None, weights=None, norm_layer=nn.BatchNorm2d, **_):
        super().__init__()
        if weights is not None:
            raise ExportError("resnet_tiny_stageact has no pretrained weights (set pretrained_backbone_weights to null)")

        def block(cin: int, cout: int, stride: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), norm_layer(cout), nn.ReLU())

        self.conv1 = nn.Conv2d(3, 8, 7, 2, 3, bias=False)
        self.bn1 = norm_layer(8)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = block(8, 8, 1)
        self.layer2 = block(8, 16, 2)
        self.layer3 = block(16, 16, 2)
        self.layer4 = block(16, 32, 2)
        self.fc = nn.Linear(32, 10)


def register_tiny_backbone() -> None:
    """Makes ``torchvision.models.resnet_tiny_stageact`` available to ACT (idempotent)."""
    import torchvision

    if not hasattr(torchvision.models, "resnet_tiny_stageact"):
        torchvision.models.resnet_tiny_stageact = _TinyResNet


# ---------------------------------------------------------------------------------------------
# Loading a checkpoint.


def load(checkpoint: Path):
    """The policy (every weight loaded) and its pre- and post-processor, from a checkpoint
    directory, with nothing downloaded."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    register_tiny_backbone()
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        if not (checkpoint / name).exists():
            raise ExportError(f"{checkpoint}: no {name} (expected a checkpoint's pretrained_model directory as "
                              "lerobot-train writes it)")
    cfg = PreTrainedConfig.from_pretrained(checkpoint, local_files_only=True)
    if cfg.type != "act":
        raise ExportError(f"{checkpoint}/config.json: type: expected \"act\", found {cfg.type!r}")
    # The backbone's ImageNet weights are in model.safetensors; asking torchvision for them would
    # download them (nothing outside the package registries is reachable, nor needed).
    cfg.pretrained_backbone_weights = None
    cfg.device = "cpu"
    policy = ACTPolicy.from_pretrained(checkpoint, config=cfg, local_files_only=True, strict=True)
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    return policy, pre, post


def _normalizer(pipeline, cls_name: str):
    for step in pipeline.steps:
        if type(step).__name__ == cls_name:
            return step
    raise ExportError(f"the processor pipeline has no {cls_name} (its steps: {[type(s).__name__ for s in pipeline.steps]})")


def contract_norm(step, key: str, feature_type) -> Norm:
    """The contract's normalisation of ``key`` as LeRobot's normaliser step applies it."""
    from lerobot.configs.types import NormalizationMode

    mode = step.norm_map.get(feature_type, NormalizationMode.IDENTITY)
    stats = (step.stats or {}).get(key)
    if mode == NormalizationMode.IDENTITY or stats is None:
        return Norm(mode="identity")

    def flat(name: str) -> list[float]:
        v = stats.get(name)
        if v is None:
            raise ExportError(f"normalisation of {key}: mode {mode.value} needs `{name}`, which the statistics lack")
        return [float(x) for x in np.asarray(v.cpu() if hasattr(v, "cpu") else v, np.float64).reshape(-1)]

    if mode == NormalizationMode.MEAN_STD:
        return Norm(mode="mean_std", mean=flat("mean"), std=flat("std"), eps=float(step.eps))
    if mode == NormalizationMode.MIN_MAX:
        return Norm(mode="min_max", min=flat("min"), max=flat("max"), eps=float(step.eps))
    raise ExportError(f"normalisation of {key}: LeRobot's {mode.value} has no counterpart in the contract "
                      "(mean_std, min_max, identity)")


class ContractACT(nn.Module):
    """LeRobot's ACT model with the contract's inputs and output (all normalised)."""

    def __init__(self, act: nn.Module, staged: bool):
        super().__init__()
        self.act = act
        self.staged = staged

    def forward(self, image: torch.Tensor, qpos: torch.Tensor, stage: torch.Tensor | None = None) -> torch.Tensor:
        from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

        batch = {OBS_STATE: qpos, OBS_IMAGES: [image]}
        if self.staged:
            batch[OBS_ENV_STATE] = stage
        return self.act(batch)[0]


def describe(policy) -> dict:
    """What the contract needs from the policy's config, refusing what it cannot carry."""
    cfg = policy.config
    cams = list(cfg.image_features)
    if len(cams) != 1:
        raise ExportError(f"the policy sees {len(cams)} cameras ({cams}); the contract has one head camera")
    if cfg.robot_state_feature is None:
        raise ExportError(f"the policy has no {STATE_KEY} input; the contract's qpos is required")
    c, h, w = cfg.image_features[cams[0]].shape
    if c != 3:
        raise ExportError(f"{cams[0]}: {c} channels, expected 3 (RGB)")
    env = cfg.env_state_feature
    if env is not None and env.shape != (len(STAGE_NAMES),):
        raise ExportError(f"{ENV_KEY} has shape {env.shape}; a stage-conditioned policy feeds the stage one-hot "
                          f"({len(STAGE_NAMES)} values) there")
    return {"camera": cams[0], "height": h, "width": w, "state_dim": cfg.robot_state_feature.shape[0],
            "action_dim": cfg.action_feature.shape[0], "chunk": cfg.chunk_size, "staged": env is not None}


def lerobot_chunk(policy, pre, post, d: dict, image_u8: np.ndarray, qpos: np.ndarray, stage: np.ndarray | None):
    """LeRobot's raw chunk for raw inputs: pre-processor → predict_action_chunk → post-processor;
    and select_action's first action through the same processors."""
    obs = {d["camera"]: torch.from_numpy(image_u8.astype(np.float32) / 255.0).permute(2, 0, 1).contiguous(),
           STATE_KEY: torch.from_numpy(qpos.astype(np.float32))}
    if d["staged"]:
        obs[ENV_KEY] = torch.from_numpy(stage.astype(np.float32))
    with torch.no_grad():
        batch = pre(dict(obs))
        chunk = post(policy.predict_action_chunk(batch))[0].numpy()
        policy.reset()
        first = post(policy.select_action(pre(dict(obs))))[0].numpy()
    return chunk, first


def export(checkpoint: Path, out: Path, name: str | None, state_names: list[str] | None, action_names: list[str] | None,
           cases: int, seed: int) -> dict:
    import onnx
    import onnxruntime as ort
    from lerobot.configs.types import FeatureType

    policy, pre, post = load(checkpoint)
    d = describe(policy)
    state_names = state_names or (STATE_NAMES if d["state_dim"] == len(STATE_NAMES) else None)
    action_names = action_names or (ACTION_NAMES if d["action_dim"] == len(ACTION_NAMES) else None)
    if state_names is None or len(state_names) != d["state_dim"]:
        raise ExportError(f"{STATE_KEY} has {d['state_dim']} values: give their names (--state-names, JSON list)")
    if action_names is None or len(action_names) != d["action_dim"]:
        raise ExportError(f"{ACTION_KEY} has {d['action_dim']} values: give their names (--action-names, JSON list)")
    norm = _normalizer(pre, "NormalizerProcessorStep")
    unnorm = _normalizer(post, "UnnormalizerProcessorStep")
    qnorm = contract_norm(norm, STATE_KEY, FeatureType.STATE)
    snorm = contract_norm(norm, ENV_KEY, FeatureType.ENV) if d["staged"] else Norm(mode="identity")
    anorm = contract_norm(unnorm, ACTION_KEY, FeatureType.ACTION)
    inorm = contract_norm(norm, d["camera"], FeatureType.VISUAL)
    if inorm.mode == "identity":
        image_mean, image_std = [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]
    elif inorm.mode == "mean_std":
        # LeRobot divides by std + eps (1e-8): 5e-8 of a ~0.2 std, far inside the golden tolerance.
        image_mean, image_std = inorm.mean, [s + inorm.eps for s in inorm.std]
    else:
        raise ExportError(f"{d['camera']}: image normalisation {inorm.mode} is not the contract's (mean/std per channel)")

    model = ContractACT(policy.model, d["staged"]).eval()
    args = (torch.zeros(1, 3, d["height"], d["width"]), torch.zeros(1, d["state_dim"]))
    names = ["image", "qpos"]
    if d["staged"]:
        args += (torch.zeros(1, len(STAGE_NAMES)),)
        names.append("stage")
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(model, args, str(out), input_names=names, output_names=["actions"], opset_version=OPSET,
                          dynamo=False, do_constant_folding=True)
    cfg = policy.config
    source = (f"LeRobot ACTPolicy ({name or out.stem}) from {checkpoint}, exported by stageact.lerobot_act; lerobot "
              f"{_lerobot_version()}, torch {torch.__version__}; backbone {cfg.vision_backbone}, d_model {cfg.dim_model}, "
              f"{cfg.n_encoder_layers} encoder / {cfg.n_decoder_layers} decoder layers")
    props = {
        "stageact.contract_version": "1",
        "stageact.chunk_size": str(d["chunk"]),
        "stageact.state_dim": str(d["state_dim"]),
        "stageact.action_dim": str(d["action_dim"]),
        "stageact.num_stages": str(len(STAGE_NAMES) if d["staged"] else 0),
        "stageact.state_names": json.dumps(state_names),
        "stageact.action_names": json.dumps(action_names),
        "stageact.stage_names": json.dumps(STAGE_NAMES if d["staged"] else []),
        "stageact.image": json.dumps({"camera": "head", "height": d["height"], "width": d["width"], "color": "RGB",
                                      "layout": "NCHW", "scale": 1.0 / 255.0, "mean": image_mean, "std": image_std}),
        "stageact.norm.qpos": json.dumps(qnorm.to_json()),
        "stageact.norm.stage": json.dumps(snorm.to_json()),
        "stageact.norm.action": json.dumps(anorm.to_json()),
        "stageact.control_hz": "30",
        "stageact.source": source,
        "stageact.decoder_layers_used": str(cfg.n_decoder_layers),
        "stageact.lerobot": json.dumps({"checkpoint": str(checkpoint), "camera": d["camera"],
                                        "stage_feature": ENV_KEY if d["staged"] else None,
                                        "lerobot": _lerobot_version(), "n_action_steps": cfg.n_action_steps}),
    }
    proto = onnx.load(str(out))
    onnx.helper.set_model_props(proto, props)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))

    # Golden cases: random raw inputs, LeRobot's own raw chunk, onnxruntime through the contract.
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    doc_cases, worst, worst_first = [], 0.0, 0.0
    stem = out.stem
    for c in range(cases):
        img = rng.integers(0, 256, (d["height"], d["width"], 3), dtype=np.uint8)
        qpos = rng.normal(0, 0.5, d["state_dim"]).astype(np.float32)
        if qnorm.mode == "mean_std":
            qpos = np.float32(qnorm.mean) + np.float32(qnorm.std) * qpos
        stage = None
        if d["staged"]:
            stage = np.zeros(len(STAGE_NAMES), np.float32)
            stage[(c * 3) % len(STAGE_NAMES)] = 1.0
        want, first = lerobot_chunk(policy, pre, post, d, img, qpos, stage)
        worst_first = max(worst_first, float(np.abs(first - want[0]).max()))
        x = (img.astype(np.float32) / np.float32(255.0) - np.float32(image_mean)) / np.float32(image_std)
        feeds = {"image": np.ascontiguousarray(x.transpose(2, 0, 1))[None], "qpos": qnorm.normalize(qpos)[None]}
        if stage is not None:
            feeds["stage"] = snorm.normalize(stage)[None]
        got = anorm.denormalize(sess.run(["actions"], feeds)[0][0])
        worst = max(worst, float(np.abs(got - want).max()))
        png = f"{stem}.golden.{c}.png"
        Image.fromarray(img, "RGB").save(out.parent / png)
        doc_cases.append({"images_png": [png], "color": "RGB", "qpos": [qpos.tolist()],
                          "stage": None if stage is None else stage.tolist(), "actions": want.tolist()})
    if worst_first > 1e-6:
        raise ExportError(f"select_action's first action differs from predict_action_chunk's by {worst_first:.2e}")
    if worst > 1e-4:
        raise ExportError(f"onnxruntime on the export differs from LeRobot's policy by {worst:.2e} (> 1e-4)")
    doc = {"model": out.name, "what": "random raw inputs and the raw chunk of LeRobot's own ACTPolicy for them "
           "(its pre-processor, predict_action_chunk, its post-processor)", "lerobot": _lerobot_version(),
           "torch": torch.__version__, "onnx_opset": OPSET, "tolerance_abs": 1e-4, "cases": doc_cases}
    (out.parent / f"{stem}.golden.json").write_text(json.dumps(doc))
    params = sum(p.numel() for p in model.parameters())
    return {"out": str(out), "bytes": out.stat().st_size, "parameters": params, "onnxruntime_vs_lerobot": worst,
            "select_action_vs_chunk": worst_first, **d}


def _lerobot_version() -> str:
    import lerobot

    return getattr(lerobot, "__version__", "?")


# ---------------------------------------------------------------------------------------------
# Randomly initialised checkpoints to test and time with.


def random_checkpoint(out: Path, size: str, staged: bool, seed: int) -> None:
    """A randomly initialised ACTPolicy saved as lerobot-train saves one, with random statistics."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    register_tiny_backbone()
    torch.manual_seed(seed)
    h, w = (96, 128) if size == "tiny" else (480, 640)
    inputs = {STATE_KEY: PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),)),
              "observation.images.head": PolicyFeature(FeatureType.VISUAL, (3, h, w))}
    if staged:
        inputs[ENV_KEY] = PolicyFeature(FeatureType.ENV, (len(STAGE_NAMES),))
    outputs = {ACTION_KEY: PolicyFeature(FeatureType.ACTION, (len(ACTION_NAMES),))}
    common = dict(input_features=inputs, output_features=outputs, pretrained_backbone_weights=None, device="cpu")
    if size == "tiny":
        cfg = ACTConfig(vision_backbone="resnet_tiny_stageact", dim_model=32, n_heads=2, dim_feedforward=64,
                        n_encoder_layers=2, n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=8, chunk_size=20,
                        n_action_steps=20, **common)
    else:
        cfg = ACTConfig(**common)  # LeRobot's defaults: ResNet-18, d_model 512, 4 + 1 layers, chunk 100
    policy = ACTPolicy(cfg)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        # Frozen batch norms start as identities; random ones make the backbone's statistics matter.
        for name, buf in policy.named_buffers():
            if "running_var" in name:
                buf.copy_(0.5 + torch.rand(buf.shape, generator=g))
            elif "running_mean" in name or name.endswith(".bias"):
                buf.copy_(0.1 * torch.randn(buf.shape, generator=g))
            elif name.endswith(".weight"):
                buf.copy_(1.0 + 0.1 * torch.randn(buf.shape, generator=g))
    rand = lambda n: torch.randn(n, generator=g)  # noqa: E731
    stats = {
        STATE_KEY: {"mean": 0.3 * rand(len(STATE_NAMES)), "std": 0.2 + torch.rand(len(STATE_NAMES), generator=g)},
        ACTION_KEY: {"mean": 0.3 * rand(len(ACTION_NAMES)), "std": 0.2 + torch.rand(len(ACTION_NAMES), generator=g)},
        "observation.images.head": {"mean": torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1),
                                    "std": torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)},
    }
    pre, post = make_act_pre_post_processors(cfg, dataset_stats=stats)
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m stageact.lerobot_act", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="a LeRobot ACTPolicy checkpoint → the ONNX contract + golden vectors")
    e.add_argument("--checkpoint", type=Path, required=True, help="the pretrained_model directory")
    e.add_argument("--out", type=Path, required=True, help="the .onnx to write (golden vectors beside it)")
    e.add_argument("--name", default=None)
    e.add_argument("--state-names", default=None, help="JSON list, when the state is not the contract's 29 values")
    e.add_argument("--action-names", default=None, help="JSON list, when the action is not the contract's 32 values")
    e.add_argument("--golden-cases", type=int, default=2)
    e.add_argument("--seed", type=int, default=7)
    r = sub.add_parser("random", help="a randomly initialised ACTPolicy checkpoint with random statistics")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--size", choices=("tiny", "full"), default="tiny")
    r.add_argument("--no-stage", action="store_true", help="without the stage as observation.environment_state")
    r.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        if args.cmd == "random":
            random_checkpoint(args.out, args.size, not args.no_stage, args.seed)
            print(f"wrote a random {args.size} ACTPolicy checkpoint to {args.out}")
        else:
            info = export(args.checkpoint, args.out, args.name,
                          json.loads(args.state_names) if args.state_names else None,
                          json.loads(args.action_names) if args.action_names else None, args.golden_cases, args.seed)
            print(json.dumps(info))
    except ExportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
