"""A small StageACT-shaped network: ACT's inference path with a stage token.

The layout follows ACT (Zhao et al. 2023) at inference time, scaled down so that it runs in a few
milliseconds on two CPU cores:

* a convolutional backbone turns the normalised image into a feature map; a 1x1 projection and a
  fixed 2-D sine positional embedding turn it into tokens (ACT uses ResNet18's layer4);
* the encoder sees ``[latent, qpos, stage?, image tokens...]``; the latent token is the projection
  of a zero latent (ACT's CVAE at inference), qpos and stage each get a Linear and a learned
  positional slot (the stage as its own token, as LeRobot's ``environment_state``);
* one decoder layer (ACT's original code computes seven but uses only the first) runs learned
  queries, one per action of the chunk, over the encoder memory; a linear head gives the chunk.

Training adds ACT's CVAE encoder (``CVAEEncoder``, not exported): it reads the qpos and the
action chunk and gives the latent's posterior; the decoder then gets a sample of it instead of the
zero latent, and the loss is L1 on the chunk plus beta times the KL divergence to N(0, I).

Everything the network sees and emits is in *model space*: the runtime (Rust, or ``Pipeline``
below for the golden vectors) normalises raw inputs and de-normalises the chunk with the stats
stored in the ONNX metadata.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn


@dataclass
class Config:
    height: int = 120
    width: int = 160
    state_dim: int = 29
    action_dim: int = 32
    num_stages: int = 5  # 0 builds the plain ACT baseline (no stage input)
    chunk_size: int = 100
    d_model: int = 128
    n_heads: int = 2  # d_head 64, ACT's head width (512 / 8); tract pays its softmax per row
    n_encoder_layers: int = 2
    dim_feedforward: int = 256
    backbone_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 128])
    latent_dim: int = 32
    n_cvae_layers: int = 2  # the training-only CVAE encoder (ACT uses 4 at d_model 512)
    history: int = 1  # k > 1: image [1, k, 3, H, W] and qpos [1, k, state_dim], oldest first
    # The camera views the image input stacks (the contract's ``stageact.image.views``): two or
    # more make it [1, V, 3, H, W] ([1, k, V, 3, H, W] with history), e.g. the two eyes of the
    # G1's binocular head camera, ["head_left", "head_right"], as Unitree's ACT deployment feeds
    # them. Each view gets the shared backbone and its own learned embedding.
    views: list[str] = field(default_factory=lambda: ["head"])
    # An extra image token of spatial-softmax keypoints (each backbone channel's expected x, y):
    # where things are in the image as explicit numbers. Without it, a backbone trained from
    # scratch (no pretrained weights here) on a few hundred demonstrations left the policy blind to
    # which side the handle is on (BENCHMARKS.md). False keeps the fixtures' graph as it was.
    keypoint_token: bool = False
    dropout: float = 0.1


def sine_position_2d(d_model: int, h: int, w: int) -> torch.Tensor:
    """DETR's normalised 2-D sine embedding, [h*w, d_model] (half the features per axis)."""
    num_pos_feats = d_model // 2
    scale = 2 * math.pi
    eps = 1e-6
    y = torch.arange(1, h + 1, dtype=torch.float32).unsqueeze(1).expand(h, w)
    x = torch.arange(1, w + 1, dtype=torch.float32).unsqueeze(0).expand(h, w)
    y = y / (h + eps) * scale
    x = x / (w + eps) * scale
    dim_t = torch.arange(num_pos_feats, dtype=torch.float32)
    dim_t = 10000 ** (2 * (dim_t // 2) / num_pos_feats)
    px = x[:, :, None] / dim_t
    py = y[:, :, None] / dim_t
    px = torch.stack((px[:, :, 0::2].sin(), px[:, :, 1::2].cos()), dim=3).flatten(2)
    py = torch.stack((py[:, :, 0::2].sin(), py[:, :, 1::2].cos()), dim=3).flatten(2)
    return torch.cat((py, px), dim=2).reshape(h * w, d_model)


class Attention(nn.Module):
    """Multi-head attention written out as matmuls on a ``[B, heads, T, d_head]`` layout.

    Same maths as ``nn.MultiheadAttention`` (no dropout at inference), but it exports to about a
    third of the Reshape/Transpose/Gather nodes, which tract pays for per op: measured 9.2 -> 7.1 ms
    per inference of the bundled model (BENCHMARKS.md).

    The scores are padded with ``-inf`` to a multiple of ``KEY_MULTIPLE`` keys before the softmax
    and sliced back after it: exp(-inf) = 0, so the weights are unchanged (exact). It is there for
    tract, whose x86 softmax runs a row through its 64-lane kernels whole only when the row is a
    multiple of 64 floats and starts aligned; an 83-key row goes through scratch copies at about
    three times the cost (BENCHMARKS.md, "Closing the gap"). On x86 the runtime now takes the
    padding out again at load (``row_softmaxes`` in ``policy/src/row_softmax.rs``, with the padded
    row's bits); exported models keep it, so that older runtimes and aarch64 run them unchanged.
    """

    KEY_MULTIPLE = 64

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads, self.d_head = heads, d // heads
        self.q, self.k, self.v, self.out = (nn.Linear(d, d) for _ in range(4))

    def forward(self, x: torch.Tensor, memory: torch.Tensor, key_bias: torch.Tensor | None = None) -> torch.Tensor:
        # Python ints: the shapes are static, and the exported Pad/Slice must be constants.
        b, t, d = (int(n) for n in x.shape)
        s = int(memory.shape[1])
        q = self.q(x).reshape(b, t, self.heads, self.d_head).transpose(1, 2)
        k = self.k(memory).reshape(b, s, self.heads, self.d_head).permute(0, 2, 3, 1)
        v = self.v(memory).reshape(b, s, self.heads, self.d_head).transpose(1, 2)
        scores = (q @ k) * (1.0 / math.sqrt(self.d_head))
        if key_bias is not None:  # [B, S]: -inf for keys to ignore (training only: padded actions)
            scores = scores + key_bias[:, None, None, :]
        pad = -s % self.KEY_MULTIPLE
        if pad:
            fill = torch.full((b, self.heads, t, pad), float("-inf"), dtype=scores.dtype)
            weights = torch.softmax(torch.cat([scores, fill], dim=-1), dim=-1)[..., :s]
        else:
            weights = torch.softmax(scores, dim=-1)
        return self.out((weights @ v).transpose(1, 2).reshape(b, t, d))


class EncoderLayer(nn.Module):
    """Post-norm transformer encoder layer (ACT's default), ReLU feed-forward."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.attn = Attention(d, heads)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ff1, self.ff2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, key_bias: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm1(x + self.drop(self.attn(x, x, key_bias)))
        return self.norm2(x + self.drop(self.ff2(torch.relu(self.ff1(x)))))


class DecoderLayer(nn.Module):
    """Post-norm decoder layer: self-attention over the queries, cross-attention to the memory."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn, self.cross_attn = Attention(d, heads), Attention(d, heads)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.ff1, self.ff2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.drop(self.self_attn(x, x)))
        x = self.norm2(x + self.drop(self.cross_attn(x, memory)))
        return self.norm3(x + self.drop(self.ff2(torch.relu(self.ff1(x)))))


class Backbone(nn.Module):
    """Stride-2 conv blocks (conv, batch norm, ReLU): 16x downsampling for four blocks."""

    def __init__(self, channels: list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU()]
            c_in = c
        self.body = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


def sine_position_1d(n: int, d_model: int) -> torch.Tensor:
    """The transformer's 1-D sine table, [n, d_model]."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    table = torch.zeros(n, d_model)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)
    return table


class CVAEEncoder(nn.Module):
    """ACT's training-time encoder q(z | qpos, actions): ``[CLS, qpos, a_1 … a_chunk]`` through a
    transformer encoder; the CLS output gives the latent's mean and log-variance. Padded actions
    (past the episode's end) are masked out of the attention."""

    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.qpos_proj = nn.Linear(cfg.state_dim, d)
        self.action_proj = nn.Linear(cfg.action_dim, d)
        self.register_buffer("pos", sine_position_1d(cfg.chunk_size + 2, d), persistent=False)
        self.layers = nn.ModuleList(
            EncoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout) for _ in range(cfg.n_cvae_layers)
        )
        self.out = nn.Linear(d, 2 * cfg.latent_dim)
        self.latent_dim = cfg.latent_dim

    def forward(self, qpos: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = qpos.shape[0]
        x = torch.cat([self.cls.expand(b, -1, -1), self.qpos_proj(qpos)[:, None], self.action_proj(actions)], dim=1)
        x = x + self.pos[None]
        bias = torch.zeros(b, x.shape[1], dtype=x.dtype, device=x.device)
        bias[:, 2:] = bias[:, 2:].masked_fill(is_pad, float("-inf"))
        for layer in self.layers:
            x = layer(x, bias)
        stats = self.out(x[:, 0])
        return stats[:, : self.latent_dim], stats[:, self.latent_dim :]


class SpatialSoftmax(nn.Module):
    """[B, C, h, w] -> [B, 2C]: per channel, the softmax over positions' expected x and y in [-1, 1]."""

    def __init__(self, h: int, w: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, h), torch.linspace(-1.0, 1.0, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], 1), persistent=False)  # [hw, 2]

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        b, c, h, w = (int(n) for n in f.shape)
        attn = torch.softmax(f.reshape(b, c, h * w), dim=-1)
        return (attn @ self.grid).reshape(b, 2 * c)


class StageACT(nn.Module):
    """Inference-time StageACT: ``forward(image, qpos[, stage]) -> actions`` in model space."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.backbone = Backbone(cfg.backbone_channels)
        self.input_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        fh, fw = cfg.height, cfg.width
        for _ in cfg.backbone_channels:
            fh, fw = (fh + 1) // 2, (fw + 1) // 2
        self.feature_hw = (fh, fw)
        self.register_buffer("image_pos", sine_position_2d(d, fh, fw), persistent=False)
        if cfg.keypoint_token:
            self.keypoints = SpatialSoftmax(fh, fw)
            self.keypoint_proj = nn.Linear(2 * self.backbone.out_channels, d)
            self.keypoint_pos = nn.Parameter(torch.zeros(1, 1, d))
        k = cfg.history
        self.qpos_proj = nn.Linear(cfg.state_dim * k, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        n_1d = 3 if cfg.num_stages > 0 else 2
        if cfg.num_stages > 0:
            self.stage_proj = nn.Linear(cfg.num_stages, d)
        self.pos_1d = nn.Embedding(n_1d, d)
        self.history_mix = nn.Linear(d * k, d) if k > 1 else None
        self.view_embed = nn.Parameter(torch.zeros(len(cfg.views), 1, d)) if len(cfg.views) > 1 else None
        self.encoder = nn.Sequential(
            *[EncoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout) for _ in range(cfg.n_encoder_layers)]
        )
        self.decoder = DecoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout)
        self.decoder_norm = nn.LayerNorm(d)
        self.query_embed = nn.Embedding(cfg.chunk_size, d)
        self.action_head = nn.Linear(d, cfg.action_dim)

    def image_tokens(self, image: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] -> [B, h*w (+1), d] with the sine positional embedding added (and the
        keypoint token first, when the config has it)."""
        features = self.backbone(image)
        f = self.input_proj(features)
        tokens = f.flatten(2).transpose(1, 2) + self.image_pos
        if self.cfg.keypoint_token:
            kp = self.keypoint_proj(self.keypoints(features)).unsqueeze(1) + self.keypoint_pos
            tokens = torch.cat([kp, tokens], dim=1)
        return tokens

    def observation_tokens(self, image: torch.Tensor) -> torch.Tensor:
        """One observation's image tokens: [B, 3, H, W], or [B, V, 3, H, W] for several views
        (each view's tokens plus its embedding, concatenated in view order)."""
        if self.view_embed is None:
            return self.image_tokens(image)
        return torch.cat([self.image_tokens(image[:, v]) + self.view_embed[v] for v in range(image.shape[1])], dim=1)

    def forward(self, image: torch.Tensor, qpos: torch.Tensor, stage: torch.Tensor | None = None) -> torch.Tensor:
        """Inference (and the exported graph): the zero latent."""
        cfg = self.cfg
        if cfg.history > 1:
            # image [B, k, (V,) 3, H, W]: per-frame tokens, mixed across time into one set of tokens.
            frames = [self.observation_tokens(image[:, i]) for i in range(cfg.history)]
        else:
            frames = [self.observation_tokens(image)]
        return self.decode(frames, qpos, stage, None)

    def decode(
        self,
        frames: list[torch.Tensor],
        qpos: torch.Tensor,
        stage: torch.Tensor | None,
        z: torch.Tensor | None,
    ) -> torch.Tensor:
        """From each observation's image tokens (``image_tokens``, oldest first), the qpos
        ([B, S] or [B, k, S]), the stage and a latent sample (``None``: zero) to the chunk. Training
        calls it with tokens computed once per distinct frame of a batch."""
        cfg = self.cfg
        b = qpos.shape[0]
        if cfg.history > 1:
            img = self.history_mix(torch.cat(frames, dim=2))
            qpos_flat = qpos.reshape(b, cfg.history * cfg.state_dim)
        else:
            img = frames[0]
            qpos_flat = qpos
        if z is None:
            z = torch.zeros(b, cfg.latent_dim, dtype=qpos.dtype, device=qpos.device)
        latent = self.latent_proj(z)
        tokens_1d = [latent, self.qpos_proj(qpos_flat)]
        if cfg.num_stages > 0:
            assert stage is not None, "a stage model needs the stage input"
            tokens_1d.append(self.stage_proj(stage))
        t1d = torch.stack(tokens_1d, dim=1) + self.pos_1d.weight.unsqueeze(0)
        memory = self.encoder(torch.cat([t1d, img], dim=1))
        queries = self.query_embed.weight.unsqueeze(0).expand(b, -1, -1)
        out = self.decoder_norm(self.decoder(queries, memory))
        return self.action_head(out)


class NanOnStage(nn.Module):
    """Wraps a stage model so that it emits NaN for every action when a chosen stage is active.

    Used by fault tests: prompting that stage must make the console abort (non-finite output).
    """

    def __init__(self, inner: StageACT, trigger_stage: int):
        super().__init__()
        self.inner = inner
        self.trigger_stage = trigger_stage

    def forward(self, image: torch.Tensor, qpos: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        actions = self.inner(image, qpos, stage)
        trigger = stage[:, self.trigger_stage].reshape(-1, 1, 1) > 0.5
        return torch.where(trigger, torch.full_like(actions, float("nan")), actions)
