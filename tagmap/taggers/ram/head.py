"""RAM's tagging head (``tagging_head.*``): a BERT encoder reduced to cross-attention + FFN layers.

Upstream builds a BERT model and then deletes its embeddings and every layer's self-attention, so
the label queries enter layer 0 directly (no position embeddings, no input LayerNorm, no pooler).
Each layer: cross-attention from the label queries to the image tokens (keys/values 512 wide),
dense + residual + LayerNorm, then the FFN (erf GELU) + residual + LayerNorm. Names mirror the
checkpoint: ``encoder.layer.{i}.crossattention.self.{query,key,value}``,
``crossattention.output.{dense,LayerNorm}``, ``intermediate.dense``, ``output.{dense,LayerNorm}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

HEAD_LAYER_NORM_EPS = 1e-12


@dataclass(frozen=True)
class TaggingHeadConfig:
    """Sizes of the tagging head. Defaults: the official q2l_config (2 layers, 768 wide, 4 heads)."""

    hidden_size: int = 768
    num_layers: int = 2
    num_heads: int = 4
    intermediate_size: int = 3072
    encoder_width: int = 512  # width of the image tokens after image_proj (hard-coded 512 upstream)
    layer_norm_eps: float = HEAD_LAYER_NORM_EPS


class CrossAttentionSelf(nn.Module):
    """Q from the label queries, K and V from the image tokens; heads are contiguous chunks."""

    def __init__(self, config: TaggingHeadConfig) -> None:
        super().__init__()
        if config.hidden_size % config.num_heads:
            raise ValueError(f"hidden size {config.hidden_size} is not a multiple of {config.num_heads} heads")
        self.num_heads = config.num_heads
        self.head_dim = config.hidden_size // config.num_heads
        self.query = nn.Linear(config.hidden_size, config.hidden_size)
        self.key = nn.Linear(config.encoder_width, config.hidden_size)
        self.value = nn.Linear(config.encoder_width, config.hidden_size)

    def _split_heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).permute(0, 2, 1, 3)

    def forward(self, queries: torch.Tensor, image_embeds: torch.Tensor) -> torch.Tensor:
        q = self._split_heads(self.query(queries))
        k = self._split_heads(self.key(image_embeds))
        v = self._split_heads(self.value(image_embeds))
        scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.head_dim)  # divided after the product
        context = torch.matmul(scores.softmax(dim=-1), v).permute(0, 2, 1, 3).contiguous()
        b, n = context.shape[:2]
        return context.view(b, n, -1)


class DenseResidualNorm(nn.Module):
    """LayerNorm(dense(x) + residual): BERT's ``*Output`` modules."""

    def __init__(self, in_features: int, out_features: int, eps: float) -> None:
        super().__init__()
        self.dense = nn.Linear(in_features, out_features)
        self.LayerNorm = nn.LayerNorm(out_features, eps=eps)  # noqa: N815 (checkpoint name)

    def forward(self, x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        return self.LayerNorm(self.dense(x) + residual)


class CrossAttention(nn.Module):
    def __init__(self, config: TaggingHeadConfig) -> None:
        super().__init__()
        self.self = CrossAttentionSelf(config)
        self.output = DenseResidualNorm(config.hidden_size, config.hidden_size, config.layer_norm_eps)

    def forward(self, queries: torch.Tensor, image_embeds: torch.Tensor) -> torch.Tensor:
        return self.output(self.self(queries, image_embeds), queries)


class Intermediate(nn.Module):
    def __init__(self, config: TaggingHeadConfig) -> None:
        super().__init__()
        self.dense = nn.Linear(config.hidden_size, config.intermediate_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.dense(x))  # BERT "gelu" = exact erf GELU


class TaggingLayer(nn.Module):
    def __init__(self, config: TaggingHeadConfig) -> None:
        super().__init__()
        self.crossattention = CrossAttention(config)
        self.intermediate = Intermediate(config)
        self.output = DenseResidualNorm(config.intermediate_size, config.hidden_size, config.layer_norm_eps)

    def forward(self, queries: torch.Tensor, image_embeds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (cross-attention block output, layer output)."""
        attended = self.crossattention(queries, image_embeds)
        return attended, self.output(self.intermediate(attended), attended)


class TaggingEncoder(nn.Module):
    def __init__(self, config: TaggingHeadConfig) -> None:
        super().__init__()
        self.layer = nn.ModuleList([TaggingLayer(config) for _ in range(config.num_layers)])


class TaggingHead(nn.Module):
    """label queries (B, N, hidden) x image tokens (B, L, 512) -> tag embeddings (B, N, hidden)."""

    def __init__(self, config: TaggingHeadConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = TaggingEncoder(config)

    def forward(
        self, queries: torch.Tensor, image_embeds: torch.Tensor, intermediates: dict[str, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """Run the layers; when ``intermediates`` is a dict, record each layer's two outputs in it."""
        hidden = queries
        for index, layer in enumerate(self.encoder.layer):
            attended, hidden = layer(hidden, image_embeds)
            if intermediates is not None:
                intermediates[f"tagging_layer{index}_crossattn_out"] = attended
                intermediates[f"tagging_layer{index}_out"] = hidden
        return hidden
