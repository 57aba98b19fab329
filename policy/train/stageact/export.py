"""Export a training checkpoint to the StageACT ONNX contract, with golden vectors.

    python -m stageact.export --checkpoint stageact-data/train/stageact/checkpoint.pt \\
        --out policy/models/stageact_door.onnx

Writes the model (opset 17, the contract's ``stageact.*`` metadata with the statistics the run
was trained with, and ``stageact.training``: the data, seeds, steps, time and the git commit of
the code that trained it) and ``<stem>.golden.json`` + ``<stem>.golden.<i>.png``: raw frames from
the training data (at model size), raw qpos and stage, and the raw chunk of the PyTorch pipeline,
which the Rust runtime's golden test reproduces within 1e-4. onnxruntime checks the file against
PyTorch before it is written.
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

from .contract import Norm, Pipeline, Stats, metadata
from .model import Config, StageACT

OPSET = 17


def lineage(base: dict) -> dict:
    """Where a checkpoint's weights came from, as the export records it: the run it started from
    (checkpoint, step, kind), the export that run was imported from, and that run's own lineage."""
    out = {"checkpoint": base["checkpoint"], "step": base["step"], "kind": base["kind"]}
    if base.get("imported_from"):
        imported = base["imported_from"]
        earlier = imported.get("training") or {}
        out["imported_from"] = {"model": imported["model"], "steps": earlier.get("steps"),
                                "git_commit": earlier.get("git_commit"), "init_from": earlier.get("init_from")}
    if base.get("init_from"):
        out["init_from"] = lineage(base["init_from"])
    return out


def load(checkpoint: Path) -> tuple[StageACT, Config, Stats, dict, int]:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    meta = state["meta"]
    cfg = Config(**meta["config"])
    policy = StageACT(cfg)
    policy.load_state_dict({k[len("policy.") :]: v for k, v in state["model"].items() if k.startswith("policy.")})
    policy.eval()
    s = meta["stats"]
    stats = Stats(
        qpos=Norm(**s["qpos"]),
        stage=Norm(**s["stage"]),
        action=Norm(**s["action"]),
        image_mean=s["image_mean"],
        image_std=s["image_std"],
    )
    return policy, cfg, stats, meta, state["step"]


def export_onnx(model: torch.nn.Module, cfg: Config, path: Path, props: dict[str, str]) -> None:
    k = cfg.history
    if k == 1:
        image, qpos = torch.zeros(1, 3, cfg.height, cfg.width), torch.zeros(1, cfg.state_dim)
    else:
        image, qpos = torch.zeros(1, k, 3, cfg.height, cfg.width), torch.zeros(1, k, cfg.state_dim)
    args: tuple = (image, qpos)
    names = ["image", "qpos"]
    if cfg.num_stages > 0:
        args += (torch.zeros(1, cfg.num_stages),)
        names.append("stage")
    torch.onnx.export(model, args, str(path), input_names=names, output_names=["actions"], opset_version=OPSET,
                      dynamo=False, do_constant_folding=True)
    proto = onnx.load(str(path))
    onnx.helper.set_model_props(proto, props)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def golden_frames(meta: dict, cfg: Config, n: int) -> list[np.ndarray]:
    """``n`` frames at model size from the training data's cache (deterministic picks)."""
    from .data import load_episodes

    runs = [Path(r) for r in meta["data"]["runs"]][:3]
    dirs = sorted({r.parent.parent for r in runs})
    cache = Path(meta["args"].get("cache") or (Path(meta["data"]["dirs"][0]).resolve().parent / "cache"))
    eps = [e for e in load_episodes(dirs, cfg.height, cfg.width, cache, include_failed=True, log=lambda *_: None)
           if e.run in {str(r) for r in runs}]
    if not eps:
        raise SystemExit("error: the checkpoint's training runs are gone; cannot take golden frames from them")
    frames = []
    for i in range(n):
        e = eps[i % len(eps)]
        frames.append(e.images[(len(e) * (i + 1)) // (n + 1)])
    return frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m stageact.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="the .onnx to write (golden vectors beside it)")
    p.add_argument("--name", default=None, help="stageact.source's model name (default: the file stem)")
    p.add_argument("--golden-cases", type=int, default=2)
    args = p.parse_args(argv)
    policy, cfg, stats, meta, step = load(args.checkpoint)
    stem = args.out.stem
    training = {
        "kind": meta["kind"],
        "steps": step,
        "batch": meta["args"]["batch"],
        "seed": meta["args"]["seed"],
        # Chunk targets cut where the stage label changes (train.py --chunk-within-stage).
        "chunk_within_stage": bool(meta["args"].get("chunk_within_stage", False)),
        "minutes": round(meta["seconds"] / 60, 1),
        "samples_per_s": round(meta.get("samples_per_s", 0.0), 1),
        "data": {k: v for k, v in meta["data"].items() if k != "runs"} | {"runs": len(meta["data"]["runs"])},
        "git_commit": meta["git_commit"],
        "torch": meta["torch"],
        "final_loss": meta["history"][-1] if meta["history"] else None,
    }
    if meta.get("init_from"):
        training["init_from"] = lineage(meta["init_from"])
    seeds = meta["data"]["seeds"]
    trained = f"trained {step} steps"
    if meta.get("init_from"):
        # "fine-tuned 4000 + 4000 steps from stageact_door.onnx (step 4000)": this run's steps, then
        # each fine-tune's before it, back to where the weights began.
        steps, base = [step], meta["init_from"]
        while base.get("init_from"):
            steps.append(base["step"])
            base = base["init_from"]
        root = (base.get("imported_from") or {}).get("model") or base["checkpoint"]
        trained = f"fine-tuned {' + '.join(map(str, steps))} steps from {Path(root).name} (step {base['step']})"
    source = (f"stageact-console {meta['kind']} ({args.name or stem}), {trained} on {len(meta['data']['runs'])} "
              f"recorded runs (seeds {seeds[0]}–{seeds[-1]}), commit {meta['git_commit']}, torch {meta['torch']}")
    props = metadata(cfg, stats, source, {"stageact.training": json.dumps(training)})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(policy, cfg, args.out, props)

    # Golden vectors from real frames, checked against onnxruntime on the way.
    import onnxruntime as ort

    sess = ort.InferenceSession(str(args.out), providers=["CPUExecutionProvider"])
    pipe = Pipeline(policy, cfg, stats)
    frames = golden_frames(meta, cfg, args.golden_cases * cfg.history)
    rng = np.random.default_rng(7)
    cases, png = [], 0
    worst = 0.0
    for c in range(args.golden_cases):
        imgs = frames[c * cfg.history : (c + 1) * cfg.history]
        qpos = [np.float32(stats.qpos.mean) + np.float32(stats.qpos.std) * rng.normal(0, 0.5, cfg.state_dim).astype(np.float32)
                for _ in imgs]
        stage = None
        if cfg.num_stages > 0:
            stage = np.zeros(cfg.num_stages, np.float32)
            stage[(c * 3) % cfg.num_stages] = 1.0
        want = pipe(imgs, qpos, stage)
        image = np.stack([pipe.image_to_model(i) for i in imgs])  # [k, 3, H, W]
        q = np.stack([stats.qpos.normalize(x) for x in qpos])  # [k, S]
        feeds = {"image": image[None], "qpos": q[None]} if cfg.history > 1 else {"image": image, "qpos": q}
        if stage is not None:
            feeds["stage"] = stats.stage.normalize(stage)[None]
        got = stats.action.denormalize(sess.run(["actions"], feeds)[0][0])
        worst = max(worst, float(np.abs(got - want).max()))
        names = []
        for img in imgs:
            name = f"{stem}.golden.{png}.png"
            Image.fromarray(img, "RGB").save(args.out.parent / name)
            names.append(name)
            png += 1
        cases.append({"images_png": names, "color": "RGB", "qpos": [q.tolist() for q in qpos],
                      "stage": None if stage is None else stage.tolist(), "actions": want.tolist()})
    if worst > 1e-4:
        print(f"error: onnxruntime differs from PyTorch by {worst:.2e} (> 1e-4)", file=sys.stderr)
        return 1
    doc = {"model": f"{stem}.onnx", "what": "raw frames from the training data, raw qpos and stage, and the raw chunk of "
           "the PyTorch pipeline (normalise, model, de-normalise)", "torch": torch.__version__, "onnx_opset": OPSET,
           "tolerance_abs": 1e-4, "cases": cases}
    (args.out.parent / f"{stem}.golden.json").write_text(json.dumps(doc))
    size = args.out.stat().st_size / 1e6
    print(f"wrote {args.out} ({size:.2f} MB, step {step}) and {len(cases)} golden cases; onnxruntime vs PyTorch {worst:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
