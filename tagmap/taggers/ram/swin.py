"""Swin Transformer image encoder of RAM / RAM++ (``visual_encoder.*``), written in plain torch.

Module and buffer names mirror the official checkpoints so that their state dict loads by name:
``patch_embed.{proj,norm}``, ``layers.{i}.blocks.{j}.{norm1,attn.{qkv,proj,relative_position_bias_table},
norm2,mlp.{fc1,fc2}}``, ``layers.{i}.downsample.{norm,reduction}``, ``norm``. The buffers
``attn.relative_position_index`` and ``attn_mask`` are computed here (``compute_buffers``) rather than
trusted from a file; a checkpoint's copies are only a cross-check.

The output is the final LayerNorm'd token sequence with its mean prepended:
(B, 1 + H*W, 8*embed_dim), e.g. (B, 145, 1536) for Swin-L at 384 px.

Numerics follow upstream exactly (order of scaling, bias and mask additions, erf GELU, LayerNorm eps
1e-5, mask value -100) because the reference logits are checked to 1e-5.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

SWIN_LAYER_NORM_EPS = 1e-5
SHIFT_MASK_VALUE = -100.0


@dataclass(frozen=True)
class SwinConfig:
    """Sizes of the Swin encoder. Defaults: Swin-L at 384 px (the official RAM / RAM++ encoder)."""

    image_size: int = 384
    patch_size: int = 4
    in_chans: int = 3
    embed_dim: int = 192
    depths: tuple[int, ...] = (2, 2, 18, 2)
    num_heads: tuple[int, ...] = (6, 12, 24, 48)
    window_size: int = 12
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    layer_norm_eps: float = SWIN_LAYER_NORM_EPS

    @property
    def num_features(self) -> int:
        """Width of the encoder output (``vision_width``): embed_dim * 2**(stages-1)."""
        return self.embed_dim * 2 ** (len(self.depths) - 1)

    @property
    def patch_grid(self) -> int:
        return self.image_size // self.patch_size


def window_partition(x: torch.Tensor, window_size: int) -> torch.Tensor:
    """(B, H, W, C) -> (B * nW, w, w, C); windows row-major over the window grid."""
    b, h, w, c = x.shape
    x = x.view(b, h // window_size, window_size, w // window_size, window_size, c)
    return x.permute(0, 1, 3, 2, 4, 5).contiguous().view(-1, window_size, window_size, c)


def window_reverse(windows: torch.Tensor, window_size: int, height: int, width: int) -> torch.Tensor:
    """Inverse of ``window_partition``: (B * nW, w, w, C) -> (B, H, W, C)."""
    batch = int(windows.shape[0] / (height * width / window_size / window_size))
    x = windows.view(batch, height // window_size, width // window_size, window_size, window_size, -1)
    return x.permute(0, 1, 3, 2, 4, 5).contiguous().view(batch, height, width, -1)


def relative_position_index(window_size: int, device: torch.device | str | None = "cpu") -> torch.Tensor:
    """(w*w, w*w) int64: table row of token pair (i, j) = (yi-yj+w-1)*(2w-1) + (xi-xj+w-1)."""
    coords = torch.stack(
        torch.meshgrid(
            torch.arange(window_size, device=device), torch.arange(window_size, device=device), indexing="ij"
        )
    ).flatten(1)  # (2, w*w): y, x of each token, row-major
    relative = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window_size - 1)
    return relative[:, :, 0] * (2 * window_size - 1) + relative[:, :, 1]


def shift_attention_mask(
    height: int, width: int, window_size: int, shift_size: int, device: torch.device | str | None = "cpu"
) -> torch.Tensor:
    """(nW, w*w, w*w) float32 additive mask of a shifted block: 0 within a region, -100 across.

    The rolled map is cut into 3x3 regions (bands [0, H-w), [H-w, H-s), [H-s, H) on each axis);
    tokens of one window that came from different regions must not attend to each other.
    """
    row_band = torch.zeros(height, dtype=torch.float32, device=device)
    row_band[height - window_size : height - shift_size] = 1
    row_band[height - shift_size :] = 2
    col_band = torch.zeros(width, dtype=torch.float32, device=device)
    col_band[width - window_size : width - shift_size] = 1
    col_band[width - shift_size :] = 2
    region = (row_band[:, None] * 3 + col_band[None, :])[None, :, :, None]  # (1, H, W, 1), labels 0..8
    region_windows = window_partition(region, window_size).view(-1, window_size * window_size)
    diff = region_windows[:, None, :] - region_windows[:, :, None]
    return diff.masked_fill(diff != 0, SHIFT_MASK_VALUE).masked_fill(diff == 0, 0.0)


class Mlp(nn.Module):
    """Linear(C, rC) -> exact (erf) GELU -> Linear(rC, C)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class WindowAttention(nn.Module):
    """Multi-head self-attention inside windows with a learnt relative position bias."""

    def __init__(self, dim: int, window_size: int, num_heads: int, qkv_bias: bool) -> None:
        super().__init__()
        self.dim = dim
        self.window_size = window_size
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window_size - 1) ** 2, num_heads))
        self.register_buffer(
            "relative_position_index",
            torch.zeros(window_size * window_size, window_size * window_size, dtype=torch.long),
        )
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def compute_buffers(self) -> None:
        """Fill ``relative_position_index`` from the window size (on the parameters' device)."""
        device = self.relative_position_bias_table.device  # computed on CPU (cheap, also for meta models)
        self.relative_position_index = relative_position_index(self.window_size).to(device)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x: (B*nW, N, C); mask: (nW, N, N) additive or None."""
        b_, n, c = x.shape
        qkv = self.qkv(x).reshape(b_, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        q = q * self.scale
        attn = q @ k.transpose(-2, -1)
        bias = self.relative_position_bias_table[self.relative_position_index.view(-1)]
        bias = bias.view(n, n, -1).permute(2, 0, 1).contiguous()
        attn = attn + bias.unsqueeze(0)
        if mask is not None:
            n_windows = mask.shape[0]
            attn = attn.view(b_ // n_windows, n_windows, self.num_heads, n, n) + mask.unsqueeze(1).unsqueeze(0)
            attn = attn.view(-1, self.num_heads, n, n)
        attn = attn.softmax(dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(b_, n, c)
        return self.proj(x)


class SwinBlock(nn.Module):
    """Pre-norm block: x += W-MSA(LN(x)) (shifted on odd blocks), x += MLP(LN(x))."""

    def __init__(
        self, dim: int, resolution: int, num_heads: int, window_size: int, shift_size: int, config: SwinConfig
    ) -> None:
        super().__init__()
        if resolution <= window_size:  # one window covers the map: no shift (upstream's rule)
            window_size = resolution
            shift_size = 0
        self.resolution = resolution
        self.window_size = window_size
        self.shift_size = shift_size
        self.norm1 = nn.LayerNorm(dim, eps=config.layer_norm_eps)
        self.attn = WindowAttention(dim, window_size, num_heads, config.qkv_bias)
        self.norm2 = nn.LayerNorm(dim, eps=config.layer_norm_eps)
        self.mlp = Mlp(dim, int(dim * config.mlp_ratio))
        if shift_size > 0:
            n_windows = (resolution // window_size) ** 2
            self.register_buffer(
                "attn_mask", torch.zeros(n_windows, window_size * window_size, window_size * window_size)
            )
        else:
            self.attn_mask: torch.Tensor | None = None

    def compute_buffers(self) -> None:
        """Fill the relative position index and (shifted blocks) the shift mask."""
        self.attn.compute_buffers()
        if self.shift_size > 0:
            device = self.attn.relative_position_bias_table.device
            self.attn_mask = shift_attention_mask(
                self.resolution, self.resolution, self.window_size, self.shift_size
            ).to(device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = w = self.resolution
        b, length, c = x.shape
        shortcut = x
        x = self.norm1(x).view(b, h, w, c)
        if self.shift_size > 0:
            x = torch.roll(x, shifts=(-self.shift_size, -self.shift_size), dims=(1, 2))
        windows = window_partition(x, self.window_size).view(-1, self.window_size * self.window_size, c)
        mask = self.attn_mask.to(windows.dtype) if self.attn_mask is not None else None
        windows = self.attn(windows, mask).view(-1, self.window_size, self.window_size, c)
        x = window_reverse(windows, self.window_size, h, w)
        if self.shift_size > 0:
            x = torch.roll(x, shifts=(self.shift_size, self.shift_size), dims=(1, 2))
        x = shortcut + x.reshape(b, h * w, c)
        return x + self.mlp(self.norm2(x))


class PatchMerging(nn.Module):
    """2x2 neighbourhood -> concat (even/even, odd/even, even/odd, odd/odd) -> LN(4C) -> Linear 4C->2C."""

    def __init__(self, dim: int, resolution: int, eps: float) -> None:
        super().__init__()
        self.resolution = resolution
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)
        self.norm = nn.LayerNorm(4 * dim, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, c = x.shape
        x = x.view(b, self.resolution, self.resolution, c)
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
        return self.reduction(self.norm(x.view(b, -1, 4 * c)))


class SwinStage(nn.Module):
    """``depth`` blocks (odd ones shifted by w//2), then patch merging except in the last stage."""

    def __init__(self, dim: int, resolution: int, depth: int, num_heads: int, last: bool, config: SwinConfig) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                SwinBlock(
                    dim,
                    resolution,
                    num_heads,
                    config.window_size,
                    0 if index % 2 == 0 else config.window_size // 2,
                    config,
                )
                for index in range(depth)
            ]
        )
        self.downsample = None if last else PatchMerging(dim, resolution, config.layer_norm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        if self.downsample is not None:
            x = self.downsample(x)
        return x


class PatchEmbed(nn.Module):
    """Conv k=stride=patch, flatten row-major to tokens, LayerNorm."""

    def __init__(self, config: SwinConfig) -> None:
        super().__init__()
        self.proj = nn.Conv2d(
            config.in_chans, config.embed_dim, kernel_size=config.patch_size, stride=config.patch_size
        )
        self.norm = nn.LayerNorm(config.embed_dim, eps=config.layer_norm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(x).flatten(2).transpose(1, 2))


class SwinTransformer(nn.Module):
    """The ``visual_encoder`` of RAM / RAM++ (no absolute position embedding, no classifier)."""

    def __init__(self, config: SwinConfig) -> None:
        super().__init__()
        if config.image_size % config.patch_size:
            raise ValueError(f"image size {config.image_size} is not a multiple of the patch size {config.patch_size}")
        self.config = config
        self.patch_embed = PatchEmbed(config)
        stages = []
        for index, (depth, heads) in enumerate(zip(config.depths, config.num_heads)):
            resolution = config.patch_grid // 2**index
            window = min(config.window_size, resolution)
            if resolution % window:
                raise ValueError(f"Swin stage {index}: resolution {resolution} is not a multiple of window {window}")
            stages.append(
                SwinStage(
                    config.embed_dim * 2**index, resolution, depth, heads, index == len(config.depths) - 1, config
                )
            )
        self.layers = nn.ModuleList(stages)
        self.norm = nn.LayerNorm(config.num_features, eps=config.layer_norm_eps)

    def compute_buffers(self) -> None:
        """Compute every block's relative position index and shift mask on the model's device."""
        for stage in self.layers:
            assert isinstance(stage, SwinStage)
            for block in stage.blocks:
                assert isinstance(block, SwinBlock)
                block.compute_buffers()

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, 1 + (S/32)^2, num_features): [mean token, normed tokens]."""
        x = self.patch_embed(pixel_values)
        for stage in self.layers:
            x = stage(x)
        x = self.norm(x)
        mean_token = F.adaptive_avg_pool1d(x.transpose(1, 2), 1).transpose(1, 2)
        return torch.cat([mean_token, x], dim=1)
