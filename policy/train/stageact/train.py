"""Train a StageACT, the ACT baseline or ACT with history on recorded runs.

    python -m stageact.train --data stageact-data/demos --kind stageact --out stageact-data/train/stageact

One code path for the three models of the paper's Table I: ``--kind stageact`` (the stage
one-hot as its own encoder token), ``--kind act`` (no stage input) and ``--kind act-history``
(the last ``--history`` observations, oldest first; ``stageact.history`` in the contract). The
objective is ACT's CVAE: L1 on the chunk (padded steps past an episode's end excluded) plus
``--kl-weight`` times the KL divergence of the latent posterior to N(0, I); the chunk is 100
actions. Normalisation (mean/std per dimension, std floored at ``--std-floor``) is computed from
the training data and exported in the contract.

Runs on the CPU (``--threads``, default 2) and uses a CUDA GPU when one is present (``--device``).
Frames are decoded and resized once into ``--cache`` (uint8 at model size). Progress is a bar
with the loss; a checkpoint (model, optimiser, schedule, RNG states, step) is written every
``--checkpoint-every`` steps and on Ctrl-C or SIGTERM, and a run started again with the same
``--out`` resumes from it. A fixed ``--seed`` reproduces a run: batches are drawn from
``(seed, step)``, so a resumed run draws the batches the uninterrupted one would have.

Export the result with ``python -m stageact.export --checkpoint OUT/checkpoint.pt``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .contract import IMAGENET_MEAN, IMAGENET_STD, STAGE_NAMES, Norm, Stats
from .data import Episode, load_episodes
from .model import Config, CVAEEncoder, StageACT

KINDS = ("stageact", "act", "act-history")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m stageact.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", type=Path, action="append", default=[], help="a data directory (DIR/runs/<id>); repeatable")
    p.add_argument("--lerobot", type=Path, action="append", default=[],
                   help="a LeRobot dataset's root, read through LeRobot's LeRobotDataset (pip install -r "
                        "requirements-lerobot.txt); repeatable, with or without --data")
    p.add_argument("--lerobot-map", type=Path, default=None,
                   help="how the LeRobot datasets' features map onto the contract (JSON; see "
                        "mappings/unitree_g1_dex3.json); default: the contract's own names")
    p.add_argument("--out", type=Path, required=True, help="where checkpoint.pt and train.json go (resumed if present)")
    p.add_argument("--kind", choices=KINDS, default="stageact", help="which model (default stageact)")
    p.add_argument("--history", type=int, default=5, help="observations seen by act-history (default 5)")
    p.add_argument("--steps", type=int, default=20000, help="optimiser steps (default 20000)")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop (checkpoint written) after this many steps while the learning-rate schedule is "
                        "for --steps: a budget cut short the way Ctrl-C would, reproducibly")
    p.add_argument("--batch", type=int, default=32, help="samples per step (default 32)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate, AdamW (default 3e-4)")
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=500, help="linear warm-up steps, then cosine to 10%% (default 500)")
    p.add_argument("--kl-weight", type=float, default=10.0, help="beta of the CVAE loss (ACT's 10)")
    p.add_argument("--std-floor", type=float, default=0.01, help="smallest std a dimension is normalised by")
    p.add_argument("--augment-shift", type=int, default=4, help="random image shift, pixels (0 = off; default 4)")
    p.add_argument("--stage-balance", type=float, default=0.5,
                   help="share of samples drawn stage-balanced (each stage equally often; the rest uniform over "
                        "ticks); short stages such as S1 and S3 are otherwise a few %% of the ticks (default 0.5)")
    p.add_argument("--chunk-within-stage", action="store_true",
                   help="stageact only: L1 on a chunk's actions only while the stage label stays the one of its "
                        "first tick (later steps are masked like padding). The console flushes a stage's "
                        "predictions when the stage changes, so those steps never run; without the mask a stage's "
                        "chunk is taught the next stage's motion, and a stage that lasts longer (a held prompt) has "
                        "no target of its own")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (weights, batches, dropout)")
    p.add_argument("--train-seeds", type=str, default=None, help="only episodes with these seeds: A-B (inclusive) or A,B,C")
    p.add_argument("--include-failed", action="store_true", help="train on failed runs too")
    p.add_argument("--cache", type=Path, default=None, help="decoded-frame cache (default: DATA/../cache)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads (default 2)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--d-model", type=int, default=128)
    p.add_argument("--no-keypoint-token", action="store_true", help="leave out the spatial-softmax image token")
    p.add_argument("--velocity-weight", type=float, default=4.0,
                   help="L1 weight of the three base-velocity actions against 1 for the joints (default 4): they are "
                        "3 of 32 dimensions, and the ones that depend on where the door is")
    p.add_argument("--velocity-loss", choices=("l1", "l2"), default="l2",
                   help="loss on the three base-velocity actions (default l2; the joints keep ACT's L1): nearly every "
                        "velocity target is exactly 0 (standing, pushing straight), so under L1 their sign gradients "
                        "outvote the few turning ticks and a model predicts 0 yaw in S1 whatever it sees")
    p.add_argument("--init-from", type=Path, default=None,
                   help="start from the weights of another run's checkpoint.pt (same kind and configuration; a fresh "
                        "optimiser); recorded in the metadata. An act-history run may start from an act run of the "
                        "same configuration: its weights are widened so that the model starts as that ACT, reading "
                        "only the newest observation (see widen_to_history)")
    p.add_argument("--no-progress", action="store_true", help="one line per checkpoint instead of a bar")
    return p.parse_args(argv)


def parse_seeds(text: str | None) -> set[int] | None:
    if not text:
        return None
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out |= set(range(int(a), int(b) + 1))
        elif part:
            out.add(int(part))
    return out


def git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=here.parent, capture_output=True, text=True).stdout
        return sha + ("-dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def compute_stats(episodes: list[Episode], floor: float, num_stages: int) -> Stats:
    q = np.concatenate([e.qpos for e in episodes])
    a = np.concatenate([e.actions for e in episodes])
    qstd = np.maximum(q.std(0), floor)
    astd = np.maximum(a.std(0), floor)
    return Stats(
        qpos=Norm("mean_std", mean=q.mean(0).tolist(), std=qstd.tolist(), eps=0.0),
        stage=Norm("identity"),
        action=Norm("mean_std", mean=a.mean(0).tolist(), std=astd.tolist(), eps=0.0),
        image_mean=IMAGENET_MEAN,
        image_std=IMAGENET_STD,
    )


def sampled_ticks(episodes: list[Episode], stage_balance: float) -> tuple[np.ndarray, np.ndarray]:
    """Every tick as (episode, t), with its sampling probability: a mix of uniform over ticks and
    uniform over the stages present (then over the ticks of the stage)."""
    ticks = np.concatenate([np.stack([np.full(len(e), i), np.arange(len(e))], 1) for i, e in enumerate(episodes)])
    stages = np.concatenate([e.stages for e in episodes]).astype(int)
    counts = np.bincount(stages, minlength=len(STAGE_NAMES)).astype(float)
    balanced = 1.0 / ((counts > 0).sum() * counts[stages])
    p = (1 - stage_balance) / len(stages) + stage_balance * balanced
    return ticks, p / p.sum()


def random_shift(x: torch.Tensor, shift: int, rng: np.random.Generator) -> torch.Tensor:
    """[N, 3, H, W] images, each shifted by up to ``shift`` px (edges replicated); 0: unchanged."""
    if shift <= 0:
        return x
    n, _, h, w = x.shape
    padded = F.pad(x, (shift, shift, shift, shift), mode="replicate")
    dx = rng.integers(0, 2 * shift + 1, n)
    dy = rng.integers(0, 2 * shift + 1, n)
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(n)])


class Batches:
    """Draws batches from the episodes, normalised, as tensors. A batch is drawn from
    ``(seed, step)`` alone, so it is the same after a resume."""

    def __init__(self, episodes: list[Episode], cfg: Config, stats: Stats, shift: int, device: torch.device,
                 stage_balance: float = 0.5, within_stage: bool = False):
        self.eps = episodes
        self.cfg = cfg
        self.within_stage = within_stage
        self.shift = shift
        self.device = device
        # Every tick, with its sampling weight: a mix of uniform over ticks and uniform over stages
        # (then over the ticks of the stage). The labels steer the sampling of every kind alike,
        # the baselines' included; they are an input only to StageACT.
        self.ticks, self.p = sampled_ticks(episodes, stage_balance)
        self.qmean = np.float32(stats.qpos.mean)
        self.qstd = np.float32(stats.qpos.std)
        self.amean = np.float32(stats.action.mean)
        self.astd = np.float32(stats.action.std)
        self.img_mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
        self.img_std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)

    def _images(self, frames: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        """[N, H, W, 3] u8 -> [N, 3, H, W] normalised, each shifted by up to ``shift`` px."""
        x = torch.from_numpy(frames).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        return (random_shift(x, self.shift, rng) - self.img_mean) / self.img_std

    def chunk(self, e: Episode, t: int) -> tuple[np.ndarray, np.ndarray]:
        k = self.cfg.chunk_size
        a = e.actions[t : t + k]
        pad = np.zeros(k, bool)
        if self.within_stage:
            # The first step whose label differs from this tick's, and everything after it.
            changed = np.flatnonzero(e.stages[t : t + k] != e.stages[t])
            if len(changed):
                pad[changed[0] :] = True
        if len(a) < k:
            pad[len(a) :] = True
            a = np.concatenate([a, np.repeat(a[-1:], k - len(a), 0)])
        return (a - self.amean) / self.astd, pad

    def draw(self, seed: int, step: int, batch: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([seed, step])
        h = self.cfg.history
        # History: segments of consecutive ticks, so a frame's backbone tokens serve every window
        # it is in (the backbone runs once per distinct frame, not h times per sample).
        seg = 8 if h > 1 else 1
        n_seg = max(1, batch // seg)
        picks = self.ticks[rng.choice(len(self.ticks), n_seg, p=self.p)]
        frames, frame_index, qpos, actions, pads, stages = [], [], [], [], [], []
        for ei, tick in picks:
            e = self.eps[ei]
            t0 = int(min(tick, max(0, len(e) - seg)))
            ticks = [min(t0 + j, len(e) - 1) for j in range(seg)]
            lo = max(0, ticks[0] - (h - 1))
            base = len(frames)
            frames.extend(e.images[lo : ticks[-1] + 1])
            for t in ticks:
                window = [max(t - i, 0) for i in range(h - 1, -1, -1)]  # oldest first; repeat the first
                frame_index.append([base + (w - lo) for w in window])
                q = (e.qpos[window] - self.qmean) / self.qstd
                qpos.append(q if h > 1 else q[0])
                a, pad = self.chunk(e, t)
                actions.append(a)
                pads.append(pad)
                stages.append(e.stages[t])
        stage_onehot = np.zeros((len(stages), max(1, self.cfg.num_stages)), np.float32)
        if self.cfg.num_stages > 0:
            stage_onehot[np.arange(len(stages)), np.asarray(stages, int)] = 1.0
        d = self.device
        return {
            "images": self._images(np.stack(frames), rng),
            "frame_index": torch.tensor(frame_index, device=d),
            "qpos": torch.from_numpy(np.asarray(qpos, np.float32)).to(d),
            "stage": torch.from_numpy(stage_onehot).to(d),
            "actions": torch.from_numpy(np.asarray(actions, np.float32)).to(d),
            "is_pad": torch.from_numpy(np.asarray(pads)).to(d),
        }


def stats_from_meta(meta: dict) -> Stats:
    """The normalisation a checkpoint was trained with."""
    return Stats(
        qpos=Norm(**meta["stats"]["qpos"]),
        stage=Norm(**meta["stats"]["stage"]),
        action=Norm(**meta["stats"]["action"]),
        image_mean=meta["stats"]["image_mean"],
        image_std=meta["stats"]["image_std"],
    )


class Trainer(torch.nn.Module):
    """The policy plus the training-only CVAE encoder; ``loss`` is ACT's objective."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.policy = StageACT(cfg)
        self.cvae = CVAEEncoder(cfg)

    def loss(
        self, b: dict[str, torch.Tensor], kl_weight: float, velocity_weight: float = 1.0, velocity_loss: str = "l1"
    ) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        tokens = self.policy.image_tokens(b["images"])  # one pass per distinct frame
        frames = [tokens[b["frame_index"][:, i]] for i in range(cfg.history)]
        qpos = b["qpos"]
        latest_q = qpos[:, -1] if cfg.history > 1 else qpos
        mu, logvar = self.cvae(latest_q, b["actions"], b["is_pad"])
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        stage = b["stage"] if cfg.num_stages > 0 else None
        pred = self.policy.decode(frames, qpos, stage, z)
        keep = (~b["is_pad"]).unsqueeze(-1).float()
        w = torch.ones(cfg.action_dim, device=pred.device)
        w[-3:] = velocity_weight  # base_vx, base_vy, base_yaw_rate (the contract's last three)
        err = pred - b["actions"]
        per = torch.abs(err)
        if velocity_loss == "l2":
            per = torch.cat([per[..., :-3], 0.5 * err[..., -3:].pow(2)], dim=-1)
        l1 = (per * keep * w).sum() / (keep.sum() * w.sum()).clamp(min=1.0)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        total = l1 + kl_weight * kl
        return total, {"loss": total.item(), "l1": l1.item(), "kl": kl.item()}


def widen_to_history(state: dict[str, torch.Tensor], cfg: Config) -> dict[str, torch.Tensor]:
    """An ACT's trained weights (history 1) as an ACT-with-history model that computes exactly what
    the ACT did: the history mix passes the newest frame's tokens through (identity on the last
    block, zero on the older frames) and the qpos projection reads only the newest state. Training
    then decides what the older observations are worth, from the ACT's behaviour rather than from
    random weights. Every other weight is the ACT's, shape for shape."""
    k, d, s = cfg.history, cfg.d_model, cfg.state_dim
    out = dict(state)
    w = state["policy.qpos_proj.weight"]
    if w.shape != (d, s):
        raise ValueError(f"policy.qpos_proj.weight: expected an ACT's [{d}, {s}], found {list(w.shape)}")
    wide = torch.zeros(d, s * k, dtype=w.dtype)
    wide[:, (k - 1) * s :] = w  # the newest observation is the last block (oldest first)
    out["policy.qpos_proj.weight"] = wide
    mix = torch.zeros(d, d * k, dtype=w.dtype)
    mix[:, (k - 1) * d :] = torch.eye(d, dtype=w.dtype)
    out["policy.history_mix.weight"] = mix
    out["policy.history_mix.bias"] = torch.zeros(d, dtype=w.dtype)
    return out


def lr_at(step: int, args: argparse.Namespace) -> float:
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    p = (step - args.warmup) / max(1, args.steps - args.warmup)
    return args.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def save_checkpoint(path: Path, trainer: Trainer, opt: torch.optim.Optimizer, step: int, meta: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "step": step,
            "model": trainer.state_dict(),
            "optimizer": opt.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "meta": meta,
        },
        tmp,
    )
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()) else "cpu")
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt_path = args.out / "checkpoint.pt"
    cfg = Config(
        height=args.height,
        width=args.width,
        num_stages=len(STAGE_NAMES) if args.kind == "stageact" else 0,
        history=args.history if args.kind == "act-history" else 1,
        d_model=args.d_model,
        keypoint_token=not args.no_keypoint_token,
    )
    if args.chunk_within_stage and args.kind != "stageact":
        print(f"error: --chunk-within-stage is for --kind stageact (--kind {args.kind} does not see the stage, and the "
              "console keeps its predictions across a stage change)", file=sys.stderr)
        return 2
    if not args.data and not args.lerobot:
        print("error: no training data: give --data DIR and/or --lerobot DIR", file=sys.stderr)
        return 2
    cache = args.cache or ((args.data or args.lerobot)[0].resolve().parent / "cache")
    t0 = time.time()
    episodes = []
    if args.data:
        episodes += load_episodes(args.data, cfg.height, cfg.width, cache, args.include_failed, parse_seeds(args.train_seeds))
    if args.lerobot:
        from .lerobot_io import Mapping, load_lerobot

        mapping = Mapping.load(args.lerobot_map) if args.lerobot_map else Mapping()
        for root in args.lerobot:
            episodes += load_lerobot(root, cfg.height, cfg.width, mapping, cache, log=lambda m: print(m, file=sys.stderr))
    frames = sum(len(e) for e in episodes)
    doors: dict[str, int] = {}
    for e in episodes:
        doors[str(e.door)] = doors.get(str(e.door), 0) + 1
    print(
        f"{len(episodes)} episodes, {frames} ticks ({frames / 30:.0f} s), doors {doors}; loaded in {time.time() - t0:.0f} s; "
        f"{args.kind}, device {device}, {args.threads} threads",
        file=sys.stderr,
    )
    resumed = ckpt_path.exists()
    if resumed:
        state = torch.load(ckpt_path, map_location=device, weights_only=False)
        meta = state["meta"]
        if meta["kind"] != args.kind or meta["config"] != asdict(cfg):
            print(f"error: {ckpt_path} is a {meta['kind']} run with another configuration; use another --out", file=sys.stderr)
            return 2
        stats = stats_from_meta(meta)
    else:
        torch.manual_seed(args.seed)
        init = None
        if args.init_from is not None:
            init = torch.load(args.init_from, map_location=device, weights_only=False)
            widen = args.kind == "act-history" and init["meta"]["kind"] == "act" and {
                **init["meta"]["config"], "history": cfg.history} == asdict(cfg)
            if widen:
                init["model"] = widen_to_history(init["model"], cfg)
            elif init["meta"]["kind"] != args.kind or init["meta"]["config"] != asdict(cfg):
                print(f"error: --init-from {args.init_from} is a {init['meta']['kind']} run with another configuration",
                      file=sys.stderr)
                return 2
        # Weights carried over keep the normalisation they were trained with.
        stats = stats_from_meta(init["meta"]) if init else compute_stats(episodes, args.std_floor, cfg.num_stages)
        meta = {
            "kind": args.kind,
            "config": asdict(cfg),
            "stats": {
                "qpos": asdict(stats.qpos),
                "stage": asdict(stats.stage),
                "action": asdict(stats.action),
                "image_mean": stats.image_mean,
                "image_std": stats.image_std,
            },
            "args": {k: [str(x) for x in v] if isinstance(v, list) else str(v) if isinstance(v, Path) else v
                     for k, v in vars(args).items()},
            "data": {
                "dirs": [str(d) for d in args.data],
                "lerobot": [str(d) for d in args.lerobot],
                "runs": [e.run for e in episodes],
                "seeds": sorted(e.seed for e in episodes if e.seed is not None),
                "doors": doors,
                "ticks": frames,
            },
            "git_commit": git_commit(),
            "torch": torch.__version__,
            "seconds": 0.0,
            "history": [],
        }
    trainer = Trainer(cfg).to(device)
    opt = torch.optim.AdamW(trainer.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    step = 0
    if resumed:
        trainer.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        step = state["step"]
        print(f"resuming {ckpt_path} at step {step}", file=sys.stderr)
    elif init is not None:
        trainer.load_state_dict(init["model"])
        # The base run's own lineage goes along, so a run fine-tuned from a fine-tune still says where
        # its weights began (an export's import, or a run from scratch).
        meta["init_from"] = {"checkpoint": str(args.init_from), "step": init["step"], "args": init["meta"].get("args"),
                             "kind": init["meta"]["kind"], "init_from": init["meta"].get("init_from")}
        if init["meta"].get("frozen_batch_norm"):
            meta["frozen_batch_norm"] = True  # weights imported from an export (import_onnx.py)
        if "imported_from" in init["meta"]:
            imported = init["meta"]["imported_from"]
            meta["init_from"]["imported_from"] = {"model": imported["model"], "training": imported.get("training")}
        print(f"starting from the weights of {args.init_from} (step {init['step']})", file=sys.stderr)
    batches = Batches(episodes, cfg, stats, args.augment_shift, device, args.stage_balance,
                      args.chunk_within_stage)
    stop = {"now": False}

    def on_signal(signum, _frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    trainer.train()
    if meta.get("frozen_batch_norm"):
        # The batch norms' statistics are folded into the imported weights: keep them fixed.
        for m in trainer.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, initial=step, desc=args.kind, unit="step", dynamic_ncols=True)
    running: dict[str, float] = {}
    started = time.time()
    seconds_before = meta["seconds"]
    samples = 0
    last = args.steps if args.stop_at is None else min(args.steps, args.stop_at)
    while step < last and not stop["now"]:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args)
        b = batches.draw(args.seed, step, args.batch)
        loss, parts = trainer.loss(b, args.kl_weight, args.velocity_weight, args.velocity_loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainer.parameters(), 10.0)
        opt.step()
        step += 1
        samples += len(b["qpos"])
        for k, v in parts.items():
            running[k] = 0.98 * running.get(k, v) + 0.02 * v
        if bar is not None:
            bar.update(1)
            bar.set_postfix(l1=f"{running['l1']:.4f}", kl=f"{running['kl']:.3f}", lr=f"{lr_at(step, args):.1e}")
        if step % args.checkpoint_every == 0 or step == args.steps:
            meta["seconds"] = seconds_before + time.time() - started
            meta["history"].append({"step": step, **{k: round(v, 5) for k, v in running.items()}})
            meta["samples_per_s"] = samples / max(1e-9, time.time() - started)
            save_checkpoint(ckpt_path, trainer, opt, step, meta)
            if args.no_progress:
                print(f"step {step}/{args.steps} l1 {running['l1']:.4f} kl {running['kl']:.3f} "
                      f"{meta['samples_per_s']:.0f} samples/s", file=sys.stderr, flush=True)
    if bar is not None:
        bar.close()
    meta["seconds"] = seconds_before + time.time() - started
    meta["samples_per_s"] = samples / max(1e-9, time.time() - started)
    save_checkpoint(ckpt_path, trainer, opt, step, meta)
    (args.out / "train.json").write_text(json.dumps({"step": step, **{k: v for k, v in meta.items() if k != "stats"}}, indent=1))
    state_word = "stopped" if stop["now"] or step < args.steps else "done"
    print(f"{state_word} at step {step}/{args.steps}: {ckpt_path} ({meta['seconds'] / 60:.1f} min of training)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
