"""The stage estimator (issue 19): from what the robot sees and feels, the probability of each stage.

    python -m stageact.estimate train --data stageact-data/demos --out stageact-data/train/estimator
    python -m stageact.estimate export --checkpoint stageact-data/train/estimator/checkpoint.pt \\
        --out policy/models/stage_estimator.onnx

Inputs per tick, the paper's cues: the head camera's frame at model size, the 29-value model
state, and the last ``--history`` ticks of the arm joints' estimated torque (``tau_est``, the
``effort`` of ``/robot/joint_state``; a press and a push show as spikes there). Labels: the stage
the run recorded on each tick (the expert's own, for demonstrations). The network is a small
convolutional image encoder and an MLP over the state and the torque history; the objective is
cross-entropy with stage-balanced sampling (S1 and S3 are a few per cent of the ticks).

Held-out episodes (``--val-every``: every k-th episode by seed) are scored at each checkpoint:
accuracy, per-stage accuracy and the confusion matrix go to ``train.json``. Checkpoints are
resumable exactly as the policy trainer's (same ``--out`` continues; batches are drawn from
``(seed, step)``).

The export is its own contract, beside the policy's: ``stageact.role`` = ``stage_estimator``,
inputs ``image`` [1, 3, H, W] (RGB in 0–1 at model size, resized as the runtime resizes),
``state`` [1, 29] and ``effort`` [1, history, 14] (raw: normalisation is inside the graph), output
``stage_probs`` [1, 5] (softmax); metadata names the stages, the state and torque joints, the
history and the image size. ``<stem>.golden.json`` holds raw inputs from the training data and the
PyTorch probabilities, checked against onnxruntime to 1e-5 before it is written.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .contract import _ARM, CONTRACT_VERSION, IMAGENET_MEAN, IMAGENET_STD, STAGE_NAMES, STATE_NAMES
from .data import ACTION_TOPIC, LABELS, DataError, Episode, load_episodes, read_summary
from .train import git_commit, parse_seeds, random_shift, sampled_ticks

STATE_TOPIC = "/robot/joint_state"
ROLE = "stage_estimator"
EFFORT_NAMES = [f"left_{j}" for j in _ARM] + [f"right_{j}" for j in _ARM]
EFFORT_CACHE_VERSION = 1


@dataclass
class EstimatorConfig:
    height: int = 60
    width: int = 80
    history: int = 8
    hidden: int = 128
    dropout: float = 0.1


def decode_effort(run_dir: Path) -> np.ndarray:
    """The arm torques [T, 14] on each acting tick of a run (the ticks ``data.decode_run`` keeps,
    in its order): the joint state recorded for that tick, else the latest one before it."""
    from mcap.reader import make_reader

    summary = read_summary(run_dir)
    path = run_dir / summary.get("recording", {}).get("file", "run.mcap")
    acting: list[int] = []
    effort_at: dict[int, list[float]] = {}
    index: list[int] | None = None
    with open(path, "rb") as f:
        for _s, channel, message in make_reader(f).iter_messages(topics=[ACTION_TOPIC, STATE_TOPIC]):
            d = json.loads(message.data)
            if channel.topic == ACTION_TOPIC:
                if d.get("action"):
                    acting.append(int(d["tick"]))
                continue
            if index is None:
                names = d.get("name") or []
                missing = [n for n in EFFORT_NAMES if n not in names]
                if missing:
                    raise DataError(f"{path}: {STATE_TOPIC} field `name`: no {missing[0]} (expected the G1's joint names)")
                index = [names.index(n) for n in EFFORT_NAMES]
            effort = d.get("effort")
            if not effort or len(effort) != len(d["name"]):
                raise DataError(f"{path}: {STATE_TOPIC} tick {d.get('tick')}: field `effort` has "
                                f"{len(effort or [])} values, expected {len(d['name'])}")
            effort_at[int(d["tick"])] = [effort[i] for i in index]
    if not acting:
        raise DataError(f"{path}: channel {ACTION_TOPIC} has no tick with an action")
    if not effort_at:
        raise DataError(f"{path}: channel {STATE_TOPIC} is empty (the torques are the estimator's input)")
    known = sorted(effort_at)
    out, j, last = [], 0, None
    for t in acting:
        while j < len(known) and known[j] <= t:
            last = effort_at[known[j]]
            j += 1
        out.append(last if last is not None else effort_at[known[0]])
    return np.asarray(out, np.float32)


def load_efforts(episodes: list[Episode], cache_dir: Path) -> list[np.ndarray]:
    """Each episode's torques, cached beside its frames."""
    from .data import _cache_key

    out = []
    for e in episodes:
        run = Path(e.run)
        f = cache_dir / f"{run.name}-effort{EFFORT_CACHE_VERSION}-{_cache_key(run, 0, 0)}.npy"
        if f.exists():
            a = np.load(f)
        else:
            a = decode_effort(run)
            tmp = f.with_suffix(".tmp.npy")
            np.save(tmp, a)
            tmp.replace(f)
        if len(a) != len(e):
            raise DataError(f"{run}: {len(a)} torque rows for {len(e)} acting ticks (the run changed since it was cached?)")
        out.append(a)
    return out


class StageEstimator(nn.Module):
    """Raw inputs in (normalisation inside), stage logits out."""

    def __init__(self, cfg: EstimatorConfig, state_mean, state_std, effort_mean, effort_std):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        self.register_buffer("state_mean", torch.as_tensor(np.float32(state_mean)))
        self.register_buffer("state_std", torch.as_tensor(np.float32(state_std)))
        self.register_buffer("effort_mean", torch.as_tensor(np.float32(effort_mean)))
        self.register_buffer("effort_std", torch.as_tensor(np.float32(effort_std)))
        self.image = nn.Sequential(
            nn.Conv2d(3, 16, 5, 2, 2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(),
        )
        proprio = len(STATE_NAMES) + cfg.history * len(EFFORT_NAMES)
        self.proprio = nn.Sequential(nn.Linear(proprio, cfg.hidden), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(64 + cfg.hidden, cfg.hidden), nn.ReLU(), nn.Dropout(cfg.dropout),
                                  nn.Linear(cfg.hidden, len(STAGE_NAMES)))

    def forward(self, image: torch.Tensor, state: torch.Tensor, effort: torch.Tensor) -> torch.Tensor:
        x = self.image((image - self.img_mean) / self.img_std)
        s = (state - self.state_mean) / self.state_std
        e = ((effort - self.effort_mean) / self.effort_std).flatten(1)
        return self.head(torch.cat([x, self.proprio(torch.cat([s, e], 1))], 1))


class Probabilities(nn.Module):
    """What the export holds: the estimator with a softmax."""

    def __init__(self, net: StageEstimator):
        super().__init__()
        self.net = net

    def forward(self, image, state, effort):
        return torch.softmax(self.net(image, state, effort), dim=1)


class Samples:
    """Ticks of the episodes as model inputs; ``draw(seed, step)`` is deterministic."""

    def __init__(self, episodes: list[Episode], efforts: list[np.ndarray], cfg: EstimatorConfig, shift: int,
                 stage_balance: float):
        self.eps, self.efforts, self.cfg, self.shift = episodes, efforts, cfg, shift
        self.ticks, self.p = sampled_ticks(episodes, stage_balance)

    def inputs(self, picks: np.ndarray, rng: np.random.Generator | None) -> tuple[torch.Tensor, ...]:
        k = self.cfg.history
        imgs, states, efforts, labels = [], [], [], []
        for ei, t in picks:
            e = self.eps[ei]
            imgs.append(e.images[t])
            states.append(e.qpos[t])
            window = [max(t - i, 0) for i in range(k - 1, -1, -1)]  # oldest first; the first tick repeated
            efforts.append(self.efforts[ei][window])
            labels.append(int(e.stages[t]))
        x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(255.0)
        if rng is not None:
            x = random_shift(x, self.shift, rng)
        return x, torch.from_numpy(np.stack(states)), torch.from_numpy(np.stack(efforts)), torch.tensor(labels)

    def draw(self, seed: int, step: int, batch: int) -> tuple[torch.Tensor, ...]:
        rng = np.random.default_rng([seed, step])
        return self.inputs(self.ticks[rng.choice(len(self.ticks), batch, p=self.p)], rng)


def score(net: StageEstimator, samples: Samples, batch: int = 256) -> dict:
    """Accuracy, per-stage accuracy and the confusion matrix (rows: label, columns: estimate)."""
    n = len(STAGE_NAMES)
    confusion = np.zeros((n, n), int)
    net.eval()
    with torch.no_grad():
        for i in range(0, len(samples.ticks), batch):
            x, s, e, y = samples.inputs(samples.ticks[i : i + batch], None)
            pred = net(x, s, e).argmax(1)
            np.add.at(confusion, (y.numpy(), pred.numpy()), 1)
    net.train()
    per = {STAGE_NAMES[i]: (round(float(confusion[i, i] / confusion[i].sum()), 4) if confusion[i].sum() else None)
           for i in range(n)}
    return {"accuracy": round(float(np.trace(confusion) / max(1, confusion.sum())), 4), "per_stage": per,
            "confusion": confusion.tolist(), "ticks": int(confusion.sum())}


def _checkpoint(path: Path, net: StageEstimator, opt, step: int, meta: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step, "meta": meta,
                "torch_rng": torch.get_rng_state()}, tmp)
    tmp.replace(path)


def train_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m stageact.estimate train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, action="append", required=True, help="a data directory (DIR/runs/<id>); repeatable")
    p.add_argument("--out", type=Path, required=True, help="where checkpoint.pt and train.json go (resumed if present)")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--history", type=int, default=8, help="ticks of arm torque seen (default 8)")
    p.add_argument("--height", type=int, default=60)
    p.add_argument("--width", type=int, default=80)
    p.add_argument("--augment-shift", type=int, default=2)
    p.add_argument("--stage-balance", type=float, default=0.7)
    p.add_argument("--val-every", type=int, default=10,
                   help="hold out every k-th episode (by its place in seed order) for scoring (0: none; default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-seeds", type=str, default=None, help="only episodes with these seeds: A-B or A,B,C")
    p.add_argument("--include-failed", action="store_true")
    p.add_argument("--labels", choices=LABELS, default="auto",
                   help="each tick's stage label: the simulator oracle's where the run recorded it (auto, the "
                        "default: a run whose stage came from an estimate is labelled by the oracle), only the "
                        "oracle's (oracle), or the run's stage (run)")
    p.add_argument("--cache", type=Path, default=None, help="decoded-frame cache (default: DATA/../cache)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--checkpoint-every", type=int, default=500)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = EstimatorConfig(height=args.height, width=args.width, history=args.history)
    cache = args.cache or (args.data[0].resolve().parent / "cache")
    eps = load_episodes(args.data, cfg.height, cfg.width, cache, args.include_failed, parse_seeds(args.train_seeds),
                        log=lambda m: print(m, file=sys.stderr), labels=args.labels)
    efforts = load_efforts(eps, cache)
    order = sorted(range(len(eps)), key=lambda i: (eps[i].seed is None, eps[i].seed, eps[i].run))
    val = {i for n, i in enumerate(order) if args.val_every and n % args.val_every == args.val_every - 1}
    if len(val) == len(eps):
        val = set()
    tr = [i for i in range(len(eps)) if i not in val]
    train_set = Samples([eps[i] for i in tr], [efforts[i] for i in tr], cfg, args.augment_shift, args.stage_balance)
    val_set = Samples([eps[i] for i in val], [efforts[i] for i in val], cfg, 0, 0.0) if val else None
    ckpt = args.out / "checkpoint.pt"
    args.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    if ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        meta = state["meta"]
        if meta["config"] != asdict(cfg):
            print(f"error: {ckpt} was trained with {meta['config']}, not {asdict(cfg)}; use another --out", file=sys.stderr)
            return 2
        st = meta["stats"]
    else:
        q = np.concatenate([e.qpos for e in train_set.eps])
        f = np.concatenate(train_set.efforts)
        st = {"state_mean": q.mean(0).tolist(), "state_std": np.maximum(q.std(0), 0.01).tolist(),
              "effort_mean": f.mean(0).tolist(), "effort_std": np.maximum(f.std(0), 0.05).tolist()}
        meta = {"config": asdict(cfg), "stats": st, "git_commit": git_commit(), "torch": torch.__version__,
                "args": {k: [str(x) for x in v] if isinstance(v, list) else str(v) if isinstance(v, Path) else v
                         for k, v in vars(args).items()},
                "data": {"dirs": [str(d) for d in args.data], "runs": [eps[i].run for i in tr],
                         "val_runs": [eps[i].run for i in sorted(val)],
                         "seeds": sorted(eps[i].seed for i in tr if eps[i].seed is not None),
                         "val_seeds": sorted(eps[i].seed for i in val if eps[i].seed is not None),
                         "ticks": int(sum(len(eps[i]) for i in tr))},
                "seconds": 0.0, "history": []}
    net = StageEstimator(cfg, st["state_mean"], st["state_std"], st["effort_mean"], st["effort_std"])
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    step = 0
    if ckpt.exists():
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        step = state["step"]
        print(f"resuming {ckpt} at step {step}", file=sys.stderr)
    print(f"{len(tr)} training episodes ({meta['data']['ticks']} ticks), {len(val)} held out", file=sys.stderr)
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    started, before, running = time.time(), meta["seconds"], None
    net.train()
    while step < args.steps and not stop["now"]:
        lr = args.lr * 0.5 * (1 + np.cos(np.pi * step / args.steps))
        for g in opt.param_groups:
            g["lr"] = lr
        x, s, e, y = train_set.draw(args.seed, step, args.batch)
        loss = F.cross_entropy(net(x, s, e), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        if step % args.checkpoint_every == 0 or step == args.steps:
            entry = {"step": step, "loss": round(running, 5)}
            if val_set is not None:
                entry["val"] = score(net, val_set)
            meta["history"].append(entry)
            meta["seconds"] = before + time.time() - started
            _checkpoint(ckpt, net, opt, step, meta)
            acc = f", held-out accuracy {entry['val']['accuracy']:.3f}" if "val" in entry else ""
            print(f"step {step}/{args.steps} loss {running:.4f}{acc}", file=sys.stderr, flush=True)
    meta["seconds"] = before + time.time() - started
    _checkpoint(ckpt, net, opt, step, meta)
    (args.out / "train.json").write_text(json.dumps({"step": step, **{k: v for k, v in meta.items() if k != "stats"}}, indent=1))
    print(f"{'stopped' if step < args.steps else 'done'} at step {step}/{args.steps}: {ckpt}", file=sys.stderr)
    return 0


def export_main(argv: list[str]) -> int:
    import onnx
    import onnxruntime as ort

    p = argparse.ArgumentParser(prog="python -m stageact.estimate export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="the .onnx to write (golden vectors beside it)")
    p.add_argument("--golden-cases", type=int, default=3)
    args = p.parse_args(argv)
    state = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    meta, step = state["meta"], state["step"]
    cfg = EstimatorConfig(**meta["config"])
    st = meta["stats"]
    net = StageEstimator(cfg, st["state_mean"], st["state_std"], st["effort_mean"], st["effort_std"])
    net.load_state_dict(state["model"])
    net.eval()
    model = Probabilities(net).eval()
    k = cfg.history
    dummy = (torch.zeros(1, 3, cfg.height, cfg.width), torch.zeros(1, len(STATE_NAMES)), torch.zeros(1, k, len(EFFORT_NAMES)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, dummy, str(args.out), input_names=["image", "state", "effort"], output_names=["stage_probs"],
                      opset_version=17, dynamo=False, do_constant_folding=True)
    last = meta["history"][-1] if meta["history"] else {}
    training = {"steps": step, "minutes": round(meta["seconds"] / 60, 1), "git_commit": meta["git_commit"],
                "torch": meta["torch"], "data": {k2: v for k2, v in meta["data"].items() if not k2.endswith("runs")}
                | {"runs": len(meta["data"]["runs"]), "val_runs": len(meta["data"]["val_runs"])},
                "held_out": last.get("val")}
    props = {
        "stageact.role": ROLE,
        "stageact.contract_version": CONTRACT_VERSION,
        "stageact.stage_names": json.dumps(STAGE_NAMES),
        "stageact.state_names": json.dumps(STATE_NAMES),
        "stageact.effort_names": json.dumps(EFFORT_NAMES),
        "stageact.history": str(k),
        "stageact.image_size": json.dumps([cfg.height, cfg.width]),
        "stageact.image_input": "RGB, 0-1, resized to image_size as the policy's image is",
        "stageact.training": json.dumps(training),
    }
    proto = onnx.load(str(args.out))
    onnx.helper.set_model_props(proto, props)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(args.out))

    # Golden cases: ticks of the training runs, raw, with PyTorch's probabilities.
    runs = [Path(r) for r in meta["data"]["runs"]]
    cache = Path(meta["args"].get("cache") or (Path(meta["data"]["dirs"][0]).resolve().parent / "cache"))
    eps = load_episodes(sorted({r.parent.parent for r in runs}), cfg.height, cfg.width, cache, include_failed=True,
                        log=lambda *_: None, labels=meta["args"].get("labels", "run"))
    eps = [e for e in eps if e.run in {str(r) for r in runs}]
    # One case per stage in turn (S1, S2, …), each the middle tick of that stage in the first
    # training episode that has it, so the cases ask for different answers.
    chosen: list[tuple[Episode, int]] = []
    for c in range(args.golden_cases):
        ep = next((e for e in eps if (e.stages == c % len(STAGE_NAMES)).any()), None)
        if ep is not None:
            ticks = np.flatnonzero(ep.stages == c % len(STAGE_NAMES))
            chosen.append((ep, int(ticks[len(ticks) // 2])))
    if not chosen:
        print("error: the checkpoint's training runs are gone; cannot take golden inputs from them", file=sys.stderr)
        return 1
    picked = list({id(e): e for e, _ in chosen}.values())
    samples = Samples(picked, load_efforts(picked, cache), cfg, 0, 0.0)
    picks = [(next(i for i, p in enumerate(picked) if p is e), t) for e, t in chosen]
    sess = ort.InferenceSession(str(args.out), providers=["CPUExecutionProvider"])
    cases, worst = [], 0.0
    for ei, t in picks:
        x, s, e, _ = samples.inputs(np.array([[ei, t]]), None)
        with torch.no_grad():
            want = model(x, s, e)[0].numpy()
        got = sess.run(["stage_probs"], {"image": x.numpy(), "state": s.numpy(), "effort": e.numpy()})[0][0]
        worst = max(worst, float(np.abs(got - want).max()))
        # The frame as recorded at model size (u8, H×W×RGB): the input is exactly it / 255.
        cases.append({"image_hwc_u8": picked[ei].images[t].tolist(), "state": s[0].tolist(), "effort": e[0].tolist(),
                      "stage_probs": want.tolist()})
    if worst > 1e-5:
        print(f"error: onnxruntime differs from PyTorch by {worst:.2e} (> 1e-5)", file=sys.stderr)
        return 1
    golden = args.out.with_name(f"{args.out.stem}.golden.json")
    golden.write_text(json.dumps({"model": args.out.name, "tolerance_abs": 1e-5, "cases": cases}))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB, step {step}) and {len(cases)} golden cases; "
          f"onnxruntime vs PyTorch {worst:.1e}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in ("train", "export"):
        print("usage: python -m stageact.estimate train|export [--help]", file=sys.stderr)
        return 2
    return (train_main if argv[0] == "train" else export_main)(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
