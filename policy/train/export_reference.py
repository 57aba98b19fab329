"""Export the reference StageACT models and their golden vectors (a developer step; CI does not run it).

Writes into ``policy/models/fixtures/`` (the runtime's test fixtures):

* ``stageact_tiny.onnx``       the bundled default: stage input, 120x160 image, chunk 100 x 32
* ``act_tiny.onnx``            the plain ACT baseline shape (no ``stage`` input, num_stages 0)
* ``stageact_nan.onnx``        emits NaN for every action while stage S5 is given (fault tests)
* ``stageact_hist2.onnx``      sees the last 2 observations (the paper's "ACT with history" shape)
* ``stageact_stereo.onnx``     takes both eyes of the binocular head camera, views head_left and
                               head_right (image [1, 2, 3, H, W]); its golden frames are whole
                               binocular images, 2W x H, that the runtime cuts in two
* ``broken_qpos28.onnx``       qpos input is [1, 28] while its metadata says state_dim 29
* ``stage_estimator_scripted.onnx``   a stage estimator (its contract) whose answer a test picks
                               by the frame's brightness: mean 0.1 -> S1, 0.3 -> S2, 0.5 -> S3,
                               0.7 -> S4, 0.9 -> S5, each with probability > 0.99 (written with
                               onnx.helper, no weights: the control loop's suggest/auto tests)
* ``<model>.golden.json`` + ``<model>.golden.<i>.png``   raw inputs and the raw expected chunk
* ``resize.golden.*``          a 480x640 frame and PIL's bilinear resize of it to 120x160

The weights are random (seeded): these models test the runtime, they are not trained policies.

Run (from the repository root, in a venv with ``pip install -r policy/train/requirements.txt``)::

    python policy/train/export_reference.py
    python policy/train/export_reference.py --only stageact_stereo   # one fixture, the others left as they are
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stageact.contract import (  # noqa: E402
    IMAGENET_MEAN,
    IMAGENET_STD,
    Norm,
    Pipeline,
    Stats,
    metadata,
)
from stageact.model import Config, NanOnStage, StageACT  # noqa: E402

OPSET = 17


def make_stats(cfg: Config, rng: np.random.Generator) -> Stats:
    s, a = cfg.state_dim, cfg.action_dim
    qpos = Norm("mean_std", mean=rng.uniform(-0.4, 0.4, s).tolist(), std=rng.uniform(0.05, 0.6, s).tolist(), eps=1e-8)
    act_mean = rng.uniform(-0.4, 0.4, a)
    act_std = rng.uniform(0.05, 0.6, a)
    act_mean[-3:] = 0.0
    act_std[-3:] = [0.3, 0.1, 0.3]
    action = Norm("mean_std", mean=act_mean.tolist(), std=act_std.tolist(), eps=0.0)
    return Stats(qpos=qpos, stage=Norm("identity"), action=action, image_mean=IMAGENET_MEAN, image_std=IMAGENET_STD)


def randomize(model: torch.nn.Module, seed: int) -> None:
    """Random weights with some spread, and non-trivial batch-norm statistics."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() >= 2:
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=g) / np.sqrt(fan_in))
            elif "norm" in name or name.endswith(".weight"):
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
        for name, b in model.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(0.1 * torch.randn(b.shape, generator=g))
            elif name.endswith("running_var"):
                b.copy_(0.5 + torch.rand(b.shape, generator=g))


def export(model: torch.nn.Module, cfg: Config, path: Path, props: dict[str, str], qpos_dim: int | None = None) -> None:
    model.eval()
    k = cfg.history
    s = qpos_dim or cfg.state_dim
    views = [len(cfg.views)] if len(cfg.views) > 1 else []
    if k == 1:
        image = torch.zeros(1, *views, 3, cfg.height, cfg.width)
        qpos = torch.zeros(1, s)
    else:
        image = torch.zeros(1, k, *views, 3, cfg.height, cfg.width)
        qpos = torch.zeros(1, k, s)
    args: tuple = (image, qpos)
    names = ["image", "qpos"]
    if cfg.num_stages > 0:
        args = args + (torch.zeros(1, cfg.num_stages),)
        names.append("stage")
    torch.onnx.export(
        model,
        args,
        str(path),
        input_names=names,
        output_names=["actions"],
        opset_version=OPSET,
        dynamo=False,
        do_constant_folding=True,
    )
    proto = onnx.load(str(path))
    onnx.helper.set_model_props(proto, props)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")


def golden(pipe: Pipeline, cfg: Config, out_dir: Path | None, stem: str, rng: np.random.Generator, stages: list[int]) -> None:
    """Writes ``<stem>.golden.*`` into ``out_dir`` (``None``: draws the same numbers, writes nothing)."""
    cases = []
    png_index = 0
    for stage_ix in stages:
        images, qposes = [], []
        # Eye views are cut from a whole binocular image, twice the model's width.
        width = cfg.width * (2 if any(v != "head" for v in cfg.views) else 1)
        for _ in range(cfg.history):
            # A smooth gradient plus noise: exercises every channel and keeps PNG files small-ish.
            yy, xx = np.mgrid[0 : cfg.height, 0:width]
            base = np.stack([xx * 255 / width, yy * 255 / cfg.height, (xx + yy) * 127 / (width + cfg.height)], -1)
            img = np.clip(base + rng.normal(0, 25, base.shape), 0, 255).astype(np.uint8)
            images.append(img)
            qposes.append(rng.uniform(-1.0, 1.0, cfg.state_dim).astype(np.float32))
        stage = None
        if cfg.num_stages > 0:
            stage = np.zeros(cfg.num_stages, np.float32)
            stage[stage_ix] = 1.0
        actions = pipe(images, qposes, stage)
        if out_dir is None:
            continue
        png_names = []
        for img in images:
            name = f"{stem}.golden.{png_index}.png"
            Image.fromarray(img, "RGB").save(out_dir / name)
            png_names.append(name)
            png_index += 1
        cases.append(
            {
                "images_png": png_names,
                "color": "RGB",
                "qpos": [q.tolist() for q in qposes],
                "stage": None if stage is None else stage.tolist(),
                "actions": actions.tolist(),
            }
        )
    if out_dir is None:
        return
    doc = {
        "model": f"{stem}.onnx",
        "what": "raw inputs and the raw action chunk of the PyTorch pipeline (normalise, model, de-normalise)",
        "torch": torch.__version__,
        "onnx_opset": OPSET,
        "tolerance_abs": 1e-4,
        "cases": cases,
    }
    (out_dir / f"{stem}.golden.json").write_text(json.dumps(doc))
    print(f"wrote {out_dir / (stem + '.golden.json')}")


def resize_golden(out_dir: Path, rng: np.random.Generator) -> None:
    yy, xx = np.mgrid[0:480, 0:640]
    base = np.stack([xx * 255 / 640, yy * 255 / 480, 128 + 100 * np.sin(xx / 17.0) * np.cos(yy / 23.0)], -1)
    img = np.clip(base + rng.normal(0, 20, base.shape), 0, 255).astype(np.uint8)
    Image.fromarray(img, "RGB").save(out_dir / "resize.golden.480x640.png")
    small = Image.fromarray(img, "RGB").resize((160, 120), Image.Resampling.BILINEAR)
    small.save(out_dir / "resize.golden.120x160.png")
    print("wrote resize goldens")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "models" / "fixtures")
    parser.add_argument("--seed", type=int, default=20261213)
    parser.add_argument("--only", action="append", default=None, metavar="STEM",
                        help="write only this fixture (repeatable); the others are computed, not written, so every "
                             "fixture comes out as a full run would make it")
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    source = f"stageact-console reference exporter (random weights), torch {torch.__version__}, opset {OPSET}"

    def want(path: Path) -> bool:
        return args.only is None or path.name.split(".")[0] in args.only

    def export_(model: torch.nn.Module, cfg: Config, path: Path, props: dict[str, str], qpos_dim: int | None = None) -> None:
        if want(path):
            export(model, cfg, path, props, qpos_dim)

    def golden_(pipe: Pipeline, cfg: Config, out_dir: Path, stem: str, rng: np.random.Generator, stages: list[int]) -> None:
        # Always run: it draws from the shared generator the later fixtures also draw from.
        golden(pipe, cfg, out_dir if want(out_dir / stem) else None, stem, rng, stages)

    # The bundled default.
    cfg = Config()
    stats = make_stats(cfg, rng)
    model = StageACT(cfg)
    randomize(model, args.seed)
    export_(model, cfg, out / "stageact_tiny.onnx", metadata(cfg, stats, source))
    golden_(Pipeline(model, cfg, stats), cfg, out, "stageact_tiny", rng, stages=[0, 3])

    # The non-stage ACT baseline.
    cfg_b = Config(num_stages=0)
    stats_b = make_stats(cfg_b, rng)
    base = StageACT(cfg_b)
    randomize(base, args.seed + 1)
    export_(base, cfg_b, out / "act_tiny.onnx", metadata(cfg_b, stats_b, source))
    golden_(Pipeline(base, cfg_b, stats_b), cfg_b, out, "act_tiny", rng, stages=[0])

    # NaN while S5 is given; the small width keeps the file small.
    cfg_n = Config(d_model=32, dim_feedforward=64, backbone_channels=[8, 16, 32, 32], n_encoder_layers=1)
    stats_n = make_stats(cfg_n, rng)
    inner = StageACT(cfg_n)
    randomize(inner, args.seed + 2)
    nan_props = metadata(cfg_n, stats_n, source, {"stageact.test.nan_on_stage": "S5"})
    export_(NanOnStage(inner, trigger_stage=4), cfg_n, out / "stageact_nan.onnx", nan_props)

    # Two observations of history.
    cfg_h = Config(d_model=32, dim_feedforward=64, backbone_channels=[8, 16, 32, 32], n_encoder_layers=1, history=2)
    stats_h = make_stats(cfg_h, rng)
    hist = StageACT(cfg_h)
    randomize(hist, args.seed + 3)
    export_(hist, cfg_h, out / "stageact_hist2.onnx", metadata(cfg_h, stats_h, source))
    golden_(Pipeline(hist, cfg_h, stats_h), cfg_h, out, "stageact_hist2", rng, stages=[1])

    # A mislabelled model: its graph takes 28 joints, its metadata claims 29.
    cfg_x = Config(state_dim=28, d_model=16, dim_feedforward=32, backbone_channels=[4, 8, 8, 16], n_encoder_layers=1, chunk_size=10)
    stats_x = make_stats(Config(), rng)
    broken = StageACT(cfg_x)
    randomize(broken, args.seed + 4)
    props_x = metadata(Config(chunk_size=10), stats_x, source)
    export_(broken, cfg_x, out / "broken_qpos28.onnx", props_x)

    # Both eyes of the binocular head camera as two views (Unitree's ACT deployment feeds them
    # so); its own generator, so that the fixtures above stay as they were made before it.
    rng_s = np.random.default_rng(args.seed + 5)
    cfg_s = Config(d_model=32, dim_feedforward=64, backbone_channels=[8, 16, 32, 32], n_encoder_layers=1,
                   views=["head_left", "head_right"])
    stats_s = make_stats(cfg_s, rng_s)
    stereo = StageACT(cfg_s)
    randomize(stereo, args.seed + 5)
    export_(stereo, cfg_s, out / "stageact_stereo.onnx", metadata(cfg_s, stats_s, source))
    golden_(Pipeline(stereo, cfg_s, stats_s), cfg_s, out, "stageact_stereo", rng_s, stages=[2, 4])

    if want(out / "stage_estimator_scripted"):
        scripted_estimator(out / "stage_estimator_scripted.onnx")

    if want(out / "resize"):
        resize_golden(out, rng)


def scripted_estimator(path: Path) -> None:
    """P(stage i) = softmax(-200 (mean(image) - c_i)^2), c = 0.1, 0.3, …, 0.9: a test sets the
    stage the estimate names by painting its frame (state and effort are read, weighted 0)."""
    from onnx import TensorProto, helper

    from stageact.contract import CONTRACT_VERSION, STAGE_NAMES, STATE_NAMES
    from stageact.estimate import EFFORT_NAMES

    h, w, k = 24, 32, 4
    c = np.array([[0.1, 0.3, 0.5, 0.7, 0.9]], np.float32)
    consts = [
        helper.make_tensor("centres", TensorProto.FLOAT, [1, 5], c.ravel()),
        helper.make_tensor("sharp", TensorProto.FLOAT, [1], [-200.0]),
        helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0]),
    ]
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["b4"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["b4", "shape11"], ["b"]),
        helper.make_node("Sub", ["b", "centres"], ["d"]),
        helper.make_node("Mul", ["d", "d"], ["d2"]),
        helper.make_node("Mul", ["d2", "sharp"], ["logits0"]),
        helper.make_node("ReduceSum", ["state"], ["s"], axes=[1], keepdims=1),
        helper.make_node("ReduceSum", ["effort"], ["e3"], axes=[1, 2], keepdims=0),
        helper.make_node("Reshape", ["e3", "shape11"], ["e"]),
        helper.make_node("Add", ["s", "e"], ["se"]),
        helper.make_node("Mul", ["se", "zero"], ["nothing"]),
        helper.make_node("Add", ["logits0", "nothing"], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["stage_probs"], axis=1),
    ]
    consts.append(helper.make_tensor("shape11", TensorProto.INT64, [2], [1, 1]))
    graph = helper.make_graph(
        nodes,
        "stage_estimator_scripted",
        [
            helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w]),
            helper.make_tensor_value_info("state", TensorProto.FLOAT, [1, len(STATE_NAMES)]),
            helper.make_tensor_value_info("effort", TensorProto.FLOAT, [1, k, len(EFFORT_NAMES)]),
        ],
        [helper.make_tensor_value_info("stage_probs", TensorProto.FLOAT, [1, 5])],
        initializer=consts,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 11)], producer_name="stageact fixtures")
    model.ir_version = 8
    helper.set_model_props(model, {
        "stageact.role": "stage_estimator",
        "stageact.contract_version": CONTRACT_VERSION,
        "stageact.stage_names": json.dumps(STAGE_NAMES),
        "stageact.state_names": json.dumps(STATE_NAMES),
        "stageact.effort_names": json.dumps(EFFORT_NAMES),
        "stageact.history": str(k),
        "stageact.image_size": json.dumps([h, w]),
        "stageact.image_input": "RGB, 0-1; the answer is picked by the mean brightness (a test fixture)",
        "stageact.training": json.dumps({"scripted": "no weights: softmax(-200 (mean(image) - c)^2)"}),
    })
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


if __name__ == "__main__":
    main()
