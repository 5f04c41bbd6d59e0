"""PyTorch timings of the networks DiSCo implements in Rust, for a side-by-side comparison
with `disco bench` on the same machine (scripts/bench_table.py joins the two JSON files).

Not part of CI: run it with a Python that has torch and torchvision,

    python scripts/bench_torch.py [--out bench_torch.json] [--repeats 5] [--only unet,dino] [--quick]

Every network is written here to match its Rust counterpart in structure and sizes (the
Rust sources named in each section), with random weights: the cost does not depend on their
values. PyTorch runs eagerly on 2 threads, the CPU budget `disco bench` is measured with;
forward-only calls run under `torch.inference_mode()`.

What one call is, per id (`ms` is the median per call of the whole batch):
- `unet-*-chunk-bB`: one DDIM-10 action chunk (10 U-Net evaluations and the DDIM updates),
  as `disco bench policy`'s `chunk_call`.
- `unet-*-train-b256`: one training update, as its `TrainingUpdate::run`: ε-MSE forward,
  backward, AdamW step and EMA update.
- `resnet18gn-S-*`: the policy's image encoder (ResNet18-GN trunk, SpatialSoftmax, Linear,
  ReLU), as `disco bench image-encoder`; `fwdbwd` is forward, `sum().backward()` with
  parameter gradients.
- `dinov2s14-224-fwd-bB`: DINOv2 ViT-S/14's final-normed patch tokens of 224 px images.
- `dynamics-*-fwdbwd-bB`: the dynamics model as DynaGuide calls it inside a guided chunk:
  observation tokens embedded once outside the call (the guide caches them per policy
  query), then forward from the action chunk and the gradient of the prediction's sum with
  respect to the chunk only (parameters frozen). The score against goal targets is left out,
  so the call is the network alone.

On a machine busy with other work, OpenMP's spin-waiting threads can make small calls a
hundred times slower (each parallel region waits for a descheduled thread); run with
`OMP_WAIT_POLICY=PASSIVE` there, and compare only timings taken under the same conditions.

`flops` is FlopCounterMode's count over one call (matrix products and convolutions only);
`bytes` is the network's parameter bytes in f32, once per call whatever the number of passes.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from typing import Callable

import torch
import torchvision
from torch import nn
from torch.nn import functional as F
from torch.utils.flop_counter import FlopCounterMode

THREADS = 2

# The playtable's shapes (crates/disco/src/bench.rs: `preset.policy(32, 7)`): 32-D
# observation rows, 2 observation steps, 7-D actions in chunks of 16.
OBS_DIM, N_OBS_STEPS, ACTION_DIM, HORIZON = 32, 2, 7, 16
PROPRIO_DIM = 8
TRAIN_TIMESTEPS, INFERENCE_STEPS = 100, 10
UNET_DOWN_DIMS = {"cpu": [64, 128, 256], "paper": [256, 512, 1024]}
# crates/disco-nn/src/dynamics.rs: `DynamicsModelConfig::cpu()` and `paper()`.
DYNAMICS_SIZES = {
    "cpu": dict(width=128, layers=3, heads=4, feed_forward=512),
    "paper": dict(width=384, layers=6, heads=8, feed_forward=2048),
}
# DINOv2 ViT-S/14 at 224 px: 16 × 16 patch tokens of width 384.
DINO_PATCHES, DINO_WIDTH = 256, 384


# --- Diffusion U-Net: diffusion_policy's ConditionalUnet1D (crates/disco-nn/src/unet.rs) -------


class SinusoidalPosEmb(nn.Module):
    """All the sines, then all the cosines, as the reference's embedding of the step."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000) / (half - 1)))
        e = t[:, None] * freqs[None, :]
        return torch.cat([e.sin(), e.cos()], dim=-1)


def conv1d_block(cin: int, cout: int, k: int, groups: int = 8) -> nn.Sequential:
    """Conv1d → GroupNorm → Mish, the U-Net's basic unit."""
    return nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM between them (`scale · h + bias`) and a residual path."""

    def __init__(self, cin: int, cout: int, cond_dim: int, k: int):
        super().__init__()
        self.blocks = nn.ModuleList([conv1d_block(cin, cout, k), conv1d_block(cout, cout, k)])
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.blocks[0](x)
        e = self.cond_encoder(cond).reshape(x.shape[0], 2, self.cout, 1)
        h = e[:, 0] * h + e[:, 1]
        return self.blocks[1](h) + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """The reference's network with global conditioning only. As there (and in the Rust port),
    every up level upsamples (diffusion_policy #86) and the full-resolution skip is unused."""

    def __init__(self, input_dim: int, global_cond_dim: int, down_dims: list[int], k: int = 5, dsed: int = 256):
        super().__init__()
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed))
        cond_dim = dsed + global_cond_dim
        dims = [input_dim] + down_dims
        in_out = list(zip(dims[:-1], dims[1:]))
        self.down_modules = nn.ModuleList(
            nn.ModuleList([
                ConditionalResidualBlock1D(din, dout, cond_dim, k),
                ConditionalResidualBlock1D(dout, dout, cond_dim, k),
                nn.Conv1d(dout, dout, 3, 2, 1) if i < len(in_out) - 1 else nn.Identity(),
            ])
            for i, (din, dout) in enumerate(in_out))
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, cond_dim, k) for _ in range(2)])
        self.up_modules = nn.ModuleList(
            nn.ModuleList([
                ConditionalResidualBlock1D(2 * dout, din, cond_dim, k),
                ConditionalResidualBlock1D(din, din, cond_dim, k),
                nn.ConvTranspose1d(din, din, 4, 2, 1),
            ])
            for din, dout in reversed(in_out[1:]))
        self.final_conv = nn.Sequential(conv1d_block(down_dims[0], down_dims[0], k), nn.Conv1d(down_dims[0], input_dim, 1))

    def forward(self, sample: torch.Tensor, timesteps: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """`sample` [B, T, input_dim], `timesteps` [B] floats, `global_cond` [B, cond] → ε [B, T, input_dim]."""
        g = torch.cat([self.diffusion_step_encoder(timesteps), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, g), g)
            skips.append(x)
            x = down(x)
        for block in self.mid_modules:
            x = block(x, g)
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, g), g))
        return self.final_conv(x).transpose(1, 2)


def unet(preset: str) -> ConditionalUnet1D:
    """The policy benchmark's network: kernel 5, FiLM, step embedding 256, GroupNorm 8."""
    return ConditionalUnet1D(ACTION_DIM, N_OBS_STEPS * OBS_DIM, UNET_DOWN_DIMS[preset])


def alphas_cumprod(n: int = TRAIN_TIMESTEPS) -> torch.Tensor:
    """ᾱ of diffusers' `squaredcos_cap_v2` schedule (the reference's), in f32 as there."""
    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = torch.tensor([min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)],
                         dtype=torch.float32)
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_chunk(net: ConditionalUnet1D, acp: torch.Tensor, batch: int, gen: torch.Generator) -> torch.Tensor:
    """One DDIM-10 chunk from fresh noise and observations (η = 0, clipped x₀, "leading"
    timesteps 90…0, final ᾱ = 1), as the Rust sampler."""
    cond = torch.rand(batch, N_OBS_STEPS * OBS_DIM, generator=gen) * 2 - 1
    x = torch.randn(batch, HORIZON, ACTION_DIM, generator=gen)
    ratio = TRAIN_TIMESTEPS // INFERENCE_STEPS
    for t in reversed(range(0, TRAIN_TIMESTEPS, ratio)):
        eps = net(x, torch.full((batch,), float(t)), cond)
        a_t = acp[t].item()
        a_prev = acp[t - ratio].item() if t >= ratio else 1.0
        x0 = ((x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)).clamp(-1, 1)
        x = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps
    return x


def ema_decay(step: int, power: float = 0.75, max_value: float = 0.9999) -> float:
    """The reference EMA's warmup decay for the update after `step` earlier ones."""
    s = max(0, step - 1)
    return 0.0 if s == 0 else min(1 - (1 + s) ** -power, max_value)


class TrainingUpdate:
    """One optimiser update as `disco bench policy` times it: ε-MSE on random data, backward,
    AdamW (the reference's lr 1e-4, betas 0.95/0.999, weight decay 1e-6) and the EMA."""

    def __init__(self, preset: str, batch: int):
        self.net = unet(preset)
        self.ema = [p.detach().clone() for p in self.net.parameters()]
        self.optim = torch.optim.AdamW(self.net.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
        self.acp = alphas_cumprod()
        self.batch = batch
        self.steps = 0
        self.gen = torch.Generator().manual_seed(0)

    def __call__(self) -> None:
        b, gen = self.batch, self.gen
        actions = torch.randn(b, HORIZON, ACTION_DIM, generator=gen)
        noise = torch.randn(b, HORIZON, ACTION_DIM, generator=gen)
        cond = torch.randn(b, N_OBS_STEPS * OBS_DIM, generator=gen)
        t = torch.randint(0, TRAIN_TIMESTEPS, (b,), generator=gen)
        a = self.acp[t].reshape(b, 1, 1)
        noisy = a.sqrt() * actions + (1 - a).sqrt() * noise
        loss = F.mse_loss(self.net(noisy, t.float(), cond), noise)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.ema_step()

    @torch.no_grad()
    def ema_step(self) -> None:
        """`ema = d·ema + (1 − d)·θ` per parameter, as the reference's EMAModel loops."""
        d = ema_decay(self.steps)
        for e, p in zip(self.ema, self.net.parameters()):
            e.mul_(d).add_(p, alpha=1 - d)
        self.steps += 1


# --- Image encoder: robomimic's ResNet18Conv + SpatialSoftmax (crates/disco-nn/src/image_encoder.rs)


def resnet18_gn_trunk() -> nn.Sequential:
    """torchvision's resnet18 without avgpool and fc, every BatchNorm2d a GroupNorm(C // 16, C)
    (diffusion_policy's `replace_bn_with_gn`)."""
    net = torchvision.models.resnet18(weights=None)
    replace_batch_norms(net)
    return nn.Sequential(*list(net.children())[:-2])


def replace_batch_norms(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(child.num_features // 16, child.num_features))
        else:
            replace_batch_norms(child)


class SpatialSoftmax(nn.Module):
    """robomimic's keypoints: 1×1 conv to 32 maps, softmax over the cells, expected (x, y)."""

    def __init__(self, channels: int, h: int, w: int, num_kp: int = 32):
        super().__init__()
        self.nets = nn.Conv2d(channels, num_kp, 1)
        pos_x, pos_y = torch.meshgrid(torch.linspace(-1, 1, w), torch.linspace(-1, 1, h), indexing="xy")
        self.register_buffer("pos_x", pos_x.reshape(1, h * w))
        self.register_buffer("pos_y", pos_y.reshape(1, h * w))
        self.num_kp = num_kp

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        h, w = feature.shape[-2:]
        attention = F.softmax(self.nets(feature).reshape(-1, h * w), dim=-1)
        x = (self.pos_x * attention).sum(dim=1, keepdim=True)
        y = (self.pos_y * attention).sum(dim=1, keepdim=True)
        return torch.cat([x, y], dim=1).reshape(-1, self.num_kp, 2)


class ImageEncoder(nn.Module):
    """One camera's encoder: images in [0, 1] → 64 features (trunk, keypoints, Linear, ReLU)."""

    def __init__(self, side: int):
        super().__init__()
        grid = math.ceil(side / 32)
        self.backbone = resnet18_gn_trunk()
        self.pool = SpatialSoftmax(512, grid, grid)
        self.linear = nn.Linear(64, 64)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return F.relu(self.linear(self.pool(self.backbone(images)).flatten(1)))


# --- DINOv2 ViT-S/14: torch hub's dinov2_vits14 (crates/disco-nn/src/dinov2/mod.rs) ---------------


class Attention(nn.Module):
    """torch hub's Attention (what MemEffAttention falls back to without xformers)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.scale = heads, (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * self.scale, qkv[1], qkv[2]
        attn = (q @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm block with LayerScale, LayerNorm ε 1e-6."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1, self.attn, self.ls1 = nn.LayerNorm(dim, eps=1e-6), Attention(dim, heads), LayerScale(dim)
        self.norm2, self.mlp, self.ls2 = nn.LayerNorm(dim, eps=1e-6), Mlp(dim, 4 * dim), LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class Dinov2(nn.Module):
    """ViT-S/14 with the 37 × 37 pretrained position grid, no registers; the position
    embedding is interpolated bicubically (with DINOv2's 0.1 offset) on every forward, as
    torch hub does. No mask token: it is only used with masks, and the Rust port has none."""

    def __init__(self, dim: int = 384, depth: int = 12, heads: int = 6, patch: int = 14, grid: int = 37):
        super().__init__()
        self.patch, self.grid = patch, grid
        self.patch_embed = nn.Conv2d(3, dim, patch, patch)
        self.cls_token = nn.Parameter(torch.randn(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + grid * grid, dim))
        self.blocks = nn.ModuleList(Block(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, side: int) -> torch.Tensor:
        g, m, dim = side // self.patch, self.grid, self.pos_embed.shape[-1]
        grid = self.pos_embed[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
        scale = (g + 0.1) / m
        grid = F.interpolate(grid, scale_factor=(scale, scale), mode="bicubic", antialias=False)
        return torch.cat([self.pos_embed[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, dim)], dim=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """`x_norm_patchtokens` [B, 256, 384] of normalised images [B, 3, 224, 224]."""
        x = self.patch_embed(images).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + self.interpolate_pos_encoding(images.shape[-1])
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1:]


# --- DynaGuide's dynamics model (crates/disco-nn/src/dynamics.rs, transformer.rs) -----------------

# `TokenLayout::playtable()`: door, drawer, button, switch, bulb, LED (1 value each), then the
# red, blue and pink blocks (6 each).
SCENE_ENTITY_DIMS = [1] * 6 + [6] * 3


class DynamicsModel(nn.Module):
    """`FinalStatePredictionDino` as the Rust port builds it: observation tokens (one per scene
    entity, or the patch tokens, projected when the width is not 384), a proprio token and an
    action token (kernel-1 Conv1d, flattened channel-major) plus a learned position
    embedding, through a post-norm ReLU `nn.TransformerEncoder`; the prediction is read at the
    observation positions (per-entity heads, or the patch tokens, projected back)."""

    def __init__(self, preset: str, image: bool):
        super().__init__()
        s = DYNAMICS_SIZES[preset]
        w = s["width"]
        self.image = image
        projected = image and w != DINO_WIDTH
        self.entity_embedders = nn.ModuleList([] if image else [nn.Linear(d, w) for d in SCENE_ENTITY_DIMS])
        self.patch_embedder = nn.Linear(DINO_WIDTH, w) if projected else nn.Identity()
        self.proprio_embedder = nn.Linear(PROPRIO_DIM, w)
        self.action_embedder = nn.Conv1d(ACTION_DIM, w // HORIZON, 1)
        n_obs = DINO_PATCHES if image else len(SCENE_ENTITY_DIMS)
        self.pos_embedding = nn.Parameter(torch.randn(1, n_obs + 2, w))
        layer = nn.TransformerEncoderLayer(w, s["heads"], s["feed_forward"], dropout=0.1, batch_first=True)
        self.transformer = nn.TransformerEncoder(layer, s["layers"], enable_nested_tensor=False)
        self.entity_heads = nn.ModuleList([] if image else [nn.Linear(w, d) for d in SCENE_ENTITY_DIMS])
        self.patch_head = nn.Linear(w, DINO_WIDTH) if projected else nn.Identity()
        self.n_obs = n_obs

    def observation_tokens(self, observation: torch.Tensor) -> torch.Tensor:
        """[B, N, W] from a scene [B, 24] or patch tokens [B, 256, 384]."""
        if self.image:
            return self.patch_embedder(observation)
        parts = observation.split(SCENE_ENTITY_DIMS, dim=1)
        return torch.stack([embed(p) for embed, p in zip(self.entity_embedders, parts)], dim=1)

    def forward(self, tokens: torch.Tensor, proprio: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The flattened prediction [B, 24] or [B, 98304] from cached observation tokens."""
        action = self.action_embedder(actions.transpose(1, 2)).flatten(1)
        x = torch.cat([tokens, self.proprio_embedder(proprio)[:, None], action[:, None]], dim=1)
        out = self.transformer(x + self.pos_embedding)[:, : self.n_obs]
        if self.image:
            return self.patch_head(out).flatten(1)
        return torch.cat([head(out[:, i]) for i, head in enumerate(self.entity_heads)], dim=1)


# --- The cases ---------------------------------------------------------------------------------


@dataclass
class Case:
    id: str
    batch: int
    # Builds the network and returns it with the timed call (built only when selected).
    build: Callable[[], tuple[nn.Module, Callable[[], object]]]


def unet_chunk_case(preset: str, batch: int) -> Case:
    def build():
        net, acp, gen = unet(preset).eval(), alphas_cumprod(), torch.Generator().manual_seed(0)
        return net, inference(lambda: ddim_chunk(net, acp, batch, gen))
    return Case(f"unet-{preset}-chunk-b{batch}", batch, build)


def unet_train_case(preset: str, batch: int) -> Case:
    def build():
        update = TrainingUpdate(preset, batch)
        return update.net, update
    return Case(f"unet-{preset}-train-b{batch}", batch, build)


def resnet_case(side: int, backward: bool, batch: int) -> Case:
    def build():
        net = ImageEncoder(side)
        images = torch.randint(0, 256, (batch, 3, side, side), generator=torch.Generator().manual_seed(0)) / 255.0
        if not backward:
            return net, inference(lambda: net(images))

        def call():
            net.zero_grad(set_to_none=True)
            net(images).sum().backward()
        return net, call
    what = "fwdbwd" if backward else "fwd"
    return Case(f"resnet18gn-{side}-{what}-b{batch}", batch, build)


def dinov2_case(batch: int) -> Case:
    def build():
        net = Dinov2().eval()
        images = torch.randn(batch, 3, 224, 224)
        return net, inference(lambda: net(images))
    return Case(f"dinov2s14-224-fwd-b{batch}", batch, build)


def dynamics_case(modality: str, preset: str, batch: int) -> Case:
    def build():
        net = DynamicsModel(preset, modality == "image").eval().requires_grad_(False)
        obs = torch.randn(batch, DINO_PATCHES, DINO_WIDTH) if net.image else torch.rand(batch, sum(SCENE_ENTITY_DIMS))
        tokens = net.observation_tokens(obs)
        proprio = torch.rand(batch, PROPRIO_DIM) * 2 - 1
        chunk = torch.randn(batch, HORIZON, ACTION_DIM)

        def call():
            # backward(inputs=…) rather than autograd.grad, which FlopCounterMode's module
            # hooks do not support.
            actions = chunk.clone().requires_grad_(True)
            net(tokens, proprio, actions).sum().backward(inputs=[actions])
            return actions.grad
        return net, call
    return Case(f"dynamics-{modality}-{preset}-fwdbwd-b{batch}", batch, build)


def inference(f: Callable[[], object]) -> Callable[[], object]:
    """`f` without autograd bookkeeping, as a forward-only Rust call has no tape."""
    def call():
        with torch.inference_mode():
            return f()
    return call


def all_cases() -> list[Case]:
    cases = []
    for preset in ("cpu", "paper"):
        cases += [unet_chunk_case(preset, 1), unet_chunk_case(preset, 64), unet_train_case(preset, 256)]
    for side in (84, 200):
        cases += [resnet_case(side, False, 50), resnet_case(side, True, 16)]
    cases += [dinov2_case(1), dinov2_case(8)]
    for modality in ("state", "image"):
        for preset in ("cpu", "paper"):
            cases += [dynamics_case(modality, preset, b) for b in (1, 8)]
    return cases


# --- Measuring ---------------------------------------------------------------------------------


def measure(case: Case, repeats: int, warmup: int) -> dict:
    """Median of `repeats` timed calls after `warmup` untimed ones. The FLOPs are counted
    first: the call after a counted one is slow (seconds), so it must not be timed."""
    net, call = case.build()
    with FlopCounterMode(display=False) as counter:
        call()
    for _ in range(warmup):
        call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    params = sum(p.numel() for p in net.parameters())
    return {"id": case.id, "ms": 1e3 * statistics.median(times), "batch": case.batch,
            "flops": float(counter.get_total_flops()), "bytes": 4.0 * params, "repeats": repeats}


def configure_threads() -> None:
    """2 compute threads; the inter-op pool can only be sized before it first runs."""
    torch.set_num_threads(THREADS)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def markdown(results: list[dict]) -> str:
    rows = ["| id | batch | ms | GFLOP | params | repeats |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        rows.append(f"| {r['id']} | {r['batch']} | {r['ms']:.2f} | {r['flops'] / 1e9:.3f} | "
                    f"{r['bytes'] / 4:,.0f} | {r['repeats']} |")
    return "\n".join(rows)


def selected(cases: list[Case], only: str | None) -> list[Case]:
    if not only:
        return cases
    wanted = [s for s in only.split(",") if s]
    return [c for c in cases if any(s in c.id for s in wanted)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="bench_torch.json", help="JSON file to write")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per id (the median is reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls before timing (at least 1)")
    parser.add_argument("--only", help="comma-separated substrings: run the ids containing one of them")
    parser.add_argument("--quick", action="store_true", help="one warm-up and one timed call per id (a smoke test)")
    args = parser.parse_args()
    repeats, warmup = (1, 1) if args.quick else (args.repeats, max(1, args.warmup))
    if repeats < 1:
        parser.error("--repeats must be at least 1")
    configure_threads()
    torch.manual_seed(0)
    cases = selected(all_cases(), args.only)
    if not cases:
        parser.error(f"--only {args.only!r} selects no id")
    results = []
    for case in cases:
        results.append(measure(case, repeats, warmup))
        print(f"{case.id}: {results[-1]['ms']:.2f} ms", file=sys.stderr, flush=True)
    report = {"source": "torch", "version": torch.__version__, "threads": torch.get_num_threads(),
              "machine": cpu_model(), "results": results}
    with open(args.out, "w") as f:
        json.dump(report, f, indent=2)
        f.write("\n")
    print()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {report['machine']}")
    print()
    print(markdown(results))


if __name__ == "__main__":
    main()
