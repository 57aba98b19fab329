"""The StageACT ONNX contract (DESIGN.md section 4), Python side.

``Stats`` are the normalisation statistics the runtime applies outside the network; ``metadata``
builds the ``stageact.*`` ``metadata_props`` for an exported model; ``Pipeline`` is the raw-to-raw
reference the golden vectors come from (the Rust runtime must reproduce it within 1e-4).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from .model import Config

CONTRACT_VERSION = "1"
STAGE_NAMES = ["S1", "S2", "S3", "S4", "S5"]
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]

_ARM = ["shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw"]
_HAND = ["thumb_0", "thumb_1", "thumb_2", "index_0", "index_1", "middle_0", "middle_1"]

# The project's state layout: left arm (G1 joints 15-21), right arm (22-28), left Dex-3 slots 0-6,
# right Dex-3 slots 0-6, waist yaw (12). Actions: the same 29 targets, then the base velocity.
STATE_NAMES = (
    [f"left_{j}" for j in _ARM]
    + [f"right_{j}" for j in _ARM]
    + [f"left_hand_{j}" for j in _HAND]
    + [f"right_hand_{j}" for j in _HAND]
    + ["waist_yaw"]
)
ACTION_NAMES = STATE_NAMES + ["base_vx", "base_vy", "base_yaw_rate"]


@dataclass
class Norm:
    mode: str  # "mean_std" | "min_max" | "identity"
    mean: list[float] | None = None
    std: list[float] | None = None
    min: list[float] | None = None
    max: list[float] | None = None
    eps: float = 0.0

    def to_json(self) -> dict:
        out: dict = {"mode": self.mode}
        for key in ("mean", "std", "min", "max"):
            value = getattr(self, key)
            if value is not None:
                out[key] = [float(v) for v in value]
        if self.mode != "identity":
            out["eps"] = float(self.eps)
        return out

    def _range(self) -> np.ndarray:
        # LeRobot's rule: a zero range is replaced by eps.
        r = np.float32(self.max) - np.float32(self.min)
        return np.where(r == 0, np.float32(self.eps), r).astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        x = x.astype(np.float32)
        if self.mode == "identity":
            return x
        if self.mode == "mean_std":
            return (x - np.float32(self.mean)) / (np.float32(self.std) + np.float32(self.eps))
        if self.mode == "min_max":
            lo, hi = np.float32(self.min), np.float32(self.max)
            return np.float32(2.0) * (x - lo) / self._range() - np.float32(1.0)
        raise ValueError(f"unknown norm mode {self.mode!r}")

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        y = y.astype(np.float32)
        if self.mode == "identity":
            return y
        if self.mode == "mean_std":
            return y * np.float32(self.std) + np.float32(self.mean)
        if self.mode == "min_max":
            return (y + np.float32(1.0)) * np.float32(0.5) * self._range() + np.float32(self.min)
        raise ValueError(f"unknown norm mode {self.mode!r}")


@dataclass
class Stats:
    qpos: Norm
    stage: Norm
    action: Norm
    image_mean: list[float]
    image_std: list[float]


def metadata(cfg: Config, stats: Stats, source: str, extra: dict[str, str] | None = None) -> dict[str, str]:
    """The ``stageact.*`` metadata_props for a model exported from ``cfg`` with ``stats``."""
    props = {
        "stageact.contract_version": CONTRACT_VERSION,
        "stageact.chunk_size": str(cfg.chunk_size),
        "stageact.state_dim": str(cfg.state_dim),
        "stageact.action_dim": str(cfg.action_dim),
        "stageact.num_stages": str(cfg.num_stages),
        "stageact.state_names": json.dumps(STATE_NAMES[: cfg.state_dim]),
        "stageact.action_names": json.dumps(ACTION_NAMES[: cfg.action_dim]),
        "stageact.stage_names": json.dumps(STAGE_NAMES[: cfg.num_stages]),
        "stageact.image": json.dumps(
            {
                "camera": "head",
                "height": cfg.height,
                "width": cfg.width,
                "color": "RGB",
                "layout": "NCHW",
                "scale": 1.0 / 255.0,
                "mean": stats.image_mean,
                "std": stats.image_std,
            }
        ),
        "stageact.norm.qpos": json.dumps(stats.qpos.to_json()),
        "stageact.norm.stage": json.dumps(stats.stage.to_json()),
        "stageact.norm.action": json.dumps(stats.action.to_json()),
        "stageact.control_hz": "30",
        "stageact.source": source,
        "stageact.decoder_layers_used": "1",
    }
    if cfg.history > 1:
        props["stageact.history"] = str(cfg.history)
    if list(cfg.views) != ["head"]:
        image = json.loads(props["stageact.image"])
        image["views"] = list(cfg.views)
        props["stageact.image"] = json.dumps(image)
    props.update(extra or {})
    return props


class Pipeline:
    """Raw inputs -> raw action chunk, exactly as the Rust runtime must compute it."""

    def __init__(self, model: torch.nn.Module, cfg: Config, stats: Stats):
        self.model = model.eval()
        self.cfg = cfg
        self.stats = stats

    def image_to_model(self, rgb_u8: np.ndarray) -> np.ndarray:
        """[H, W, 3] u8 RGB -> [3, H, W] f32 normalised."""
        x = rgb_u8.astype(np.float32) * np.float32(1.0 / 255.0)
        x = (x - np.float32(self.stats.image_mean)) / np.float32(self.stats.image_std)
        return np.ascontiguousarray(x.transpose(2, 0, 1))

    def views_to_model(self, rgb_u8: np.ndarray) -> np.ndarray:
        """The head image as received -> [3, H, W], or [V, 3, H, W] for several views: an eye
        view is a half of a binocular image (wider than 2:1), each resized on its own with PIL's
        bilinear filter where its size differs from the model's."""
        views = list(self.cfg.views)
        out = []
        for view in views:
            img = rgb_u8
            if view != "head":
                h, w = img.shape[:2]
                assert w > 2 * h, f"view {view} needs a binocular image, got {w}x{h}"
                half = w // 2
                img = img[:, :half] if view == "head_left" else img[:, half : 2 * half]
            if img.shape[:2] != (self.cfg.height, self.cfg.width):
                img = np.asarray(Image.fromarray(np.ascontiguousarray(img), "RGB").resize(
                    (self.cfg.width, self.cfg.height), Image.Resampling.BILINEAR))
            out.append(self.image_to_model(img))
        return out[0] if views == ["head"] else np.stack(out)

    @torch.no_grad()
    def __call__(self, images_u8: list[np.ndarray], qpos: list[np.ndarray], stage: np.ndarray | None) -> np.ndarray:
        """``images_u8``/``qpos`` hold ``history`` observations, oldest first."""
        k = self.cfg.history
        imgs = np.stack([self.views_to_model(im) for im in images_u8])  # [k, (V,) 3, H, W]
        qs = np.stack([self.stats.qpos.normalize(q) for q in qpos])  # [k, S]
        if k == 1:
            image_t = torch.from_numpy(imgs)  # [1, 3, H, W]
            qpos_t = torch.from_numpy(qs)  # [1, S]
        else:
            image_t = torch.from_numpy(imgs).unsqueeze(0)
            qpos_t = torch.from_numpy(qs).unsqueeze(0)
        args = [image_t, qpos_t]
        if self.cfg.num_stages > 0:
            assert stage is not None
            args.append(torch.from_numpy(self.stats.stage.normalize(stage)).unsqueeze(0))
        out = self.model(*args)[0].numpy()
        return self.stats.action.denormalize(out)
