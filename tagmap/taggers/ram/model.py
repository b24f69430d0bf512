"""RAM and RAM++ tagging models (image -> per-tag logits) in plain torch.

``RamModel`` holds exactly the tagging path of upstream's ``RAM`` / ``RAM_plus``:
``visual_encoder`` (Swin), ``image_proj`` (vision width -> 512), ``label_embed`` (RAM: N x 512;
RAM++: N*51 description embeddings x 512), ``reweight_scale`` (RAM++ only, 0-d, exp'd at run time),
``wordvec_proj`` (512 -> head width; an identity without parameters when the head is 512 wide, as
upstream), ``tagging_head`` and ``fc`` (head width -> 1). The captioning parts of RAM
(``tag_encoder``, ``text_decoder``) are not built: tagging never uses them.

``RamArchitecture`` says which sizes to build: ``RamArchitecture.full_size(num_tags, plus)`` is the
official Swin-L 384 model; ``RamArchitecture.from_config_json`` reads the config files of
``shared/data/ram-reference`` (e.g. ``tiny_ram_config.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from tagmap.errors import InputError
from tagmap.taggers.ram.head import TaggingHead, TaggingHeadConfig
from tagmap.taggers.ram.swin import SwinConfig, SwinTransformer

LABEL_EMBED_WIDTH = 512
DESCRIPTIONS_PER_TAG = 51  # RAM++: LLM-written descriptions per tag in label_embed
FULL_SIZE_IMAGE_SIZE = 384
DEFAULT_THRESHOLD = 0.68  # upstream's constructor default, used for tags a threshold file lacks


@dataclass(frozen=True)
class RamArchitecture:
    """Everything that fixes the shapes of a RAM / RAM++ tagging model."""

    plus: bool
    num_tags: int
    swin: SwinConfig = field(default_factory=SwinConfig)
    head: TaggingHeadConfig = field(default_factory=TaggingHeadConfig)
    descriptions_per_tag: int = DESCRIPTIONS_PER_TAG  # RAM++ only
    label_embed_width: int = LABEL_EMBED_WIDTH

    @property
    def image_size(self) -> int:
        return self.swin.image_size

    @property
    def label_embed_rows(self) -> int:
        return self.num_tags * self.descriptions_per_tag if self.plus else self.num_tags

    @classmethod
    def full_size(cls, num_tags: int, plus: bool) -> RamArchitecture:
        """The official ram_swin_large_14m / ram_plus_swin_large_14m architecture (Swin-L, 384 px)."""
        return cls(plus=plus, num_tags=num_tags)

    @classmethod
    def from_config(cls, config: dict[str, Any], source: str = "model config") -> RamArchitecture:
        """Build from a ram-reference style config dict (keys ``model``, ``swin``, tagging-head BERT config)."""
        try:
            kind = str(config.get("model", ""))
            plus = "plus" in kind.lower() or "++" in kind
            swin = config["swin"]
            head = next(
                (
                    config[key]
                    for key in ("tagging_head_bert (q2l_config)", "tagging_head", "q2l_config")
                    if key in config
                ),
                None,
            )
            if head is None:
                raise KeyError("tagging_head_bert (q2l_config)")
            image_size = int(config.get("image_size", swin.get("image_res", FULL_SIZE_IMAGE_SIZE)))
            tags = config.get("tags")
            num_tags = int(config.get("num_tags", len(tags) if tags is not None else 0))
            if num_tags <= 0:
                raise KeyError("num_tags")
            swin_config = SwinConfig(
                image_size=image_size,
                patch_size=int(swin.get("patch_size", 4)),
                in_chans=int(swin.get("in_chans", 3)),
                embed_dim=int(swin["embed_dim"]),
                depths=tuple(int(d) for d in swin["depths"]),
                num_heads=tuple(int(h) for h in swin["num_heads"]),
                window_size=int(swin["window_size"]),
                mlp_ratio=float(swin.get("mlp_ratio", 4.0)),
                qkv_bias=bool(swin.get("qkv_bias", True)),
                layer_norm_eps=float(swin.get("layer_norm_eps", 1e-5)),
            )
            if swin.get("ape"):
                raise InputError(f"{source}: absolute position embeddings (ape=true) are not supported; RAM uses none")
            if swin.get("qk_scale") is not None:
                raise InputError(f"{source}: a custom qk_scale is not supported; RAM uses head_dim**-0.5 (null)")
            if head.get("hidden_act", "gelu") != "gelu":
                raise InputError(
                    f"{source}: tagging head activation {head['hidden_act']!r} is not supported (only 'gelu')"
                )
            head_config = TaggingHeadConfig(
                hidden_size=int(head["hidden_size"]),
                num_layers=int(head["num_hidden_layers"]),
                num_heads=int(head["num_attention_heads"]),
                intermediate_size=int(head["intermediate_size"]),
                encoder_width=int(config.get("label_embed_width", LABEL_EMBED_WIDTH)),
                layer_norm_eps=float(head.get("layer_norm_eps", 1e-12)),
            )
            if "vision_width" in swin and int(swin["vision_width"]) != swin_config.num_features:
                raise InputError(
                    f"{source}: swin.vision_width {swin['vision_width']} != embed_dim*2**(stages-1) = "
                    f"{swin_config.num_features}; fix the config"
                )
            return cls(
                plus=plus,
                num_tags=num_tags,
                swin=swin_config,
                head=head_config,
                descriptions_per_tag=int(config.get("descriptions_per_tag", DESCRIPTIONS_PER_TAG)),
                label_embed_width=int(config.get("label_embed_width", LABEL_EMBED_WIDTH)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"{source}: not a RAM model config (missing or bad entry {exc}); pass a config like "
                "shared/data/ram-reference/tiny_ram_config.json, or omit --model-config for the official full size"
            ) from exc

    @classmethod
    def from_config_json(cls, path: str | Path) -> tuple[RamArchitecture, dict[str, Any]]:
        """Read a config file; returns the architecture and the raw dict (for its tags / thresholds)."""
        path = Path(path)
        try:
            config = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise InputError(f"{path}: model config not found; pass an existing JSON file to --model-config") from exc
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: cannot read the model config as JSON ({exc}); fix or replace the file") from exc
        if not isinstance(config, dict):
            raise InputError(f"{path}: model config must be a JSON object like tiny_ram_config.json")
        return cls.from_config(config, source=str(path)), config


class RamModel(nn.Module):
    """The tagging path of RAM / RAM++: ``forward_logits(pixel_values) -> (B, num_tags)`` logits."""

    def __init__(self, architecture: RamArchitecture) -> None:
        super().__init__()
        self.architecture = architecture
        self.visual_encoder = SwinTransformer(architecture.swin)
        self.image_proj = nn.Linear(architecture.swin.num_features, architecture.label_embed_width)
        self.label_embed = nn.Parameter(torch.zeros(architecture.label_embed_rows, architecture.label_embed_width))
        if architecture.plus:
            self.reweight_scale = nn.Parameter(torch.tensor(0.0))
        hidden = architecture.head.hidden_size
        # Upstream keeps the 512-d label embeddings as they are when the head is 512 wide.
        self.wordvec_proj: nn.Module = (
            nn.Identity()
            if hidden == architecture.label_embed_width
            else nn.Linear(architecture.label_embed_width, hidden)
        )
        self.tagging_head = TaggingHead(architecture.head)
        self.fc = nn.Linear(hidden, 1)

    def compute_buffers(self) -> None:
        """(Re)compute the Swin buffers (relative position indices, shift masks) on the model's device."""
        self.visual_encoder.compute_buffers()

    def label_queries(
        self, image_embeds: torch.Tensor, intermediates: dict[str, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """Tagging-head input (B, N, hidden). RAM: ReLU(wordvec_proj(label_embed)), the same for
        every image. RAM++: each tag's 51 description embeddings averaged with softmax weights from
        their scaled dot product with the image's L2-normalised first (mean) token."""
        batch = image_embeds.shape[0]
        if not self.architecture.plus:
            projected = self.wordvec_proj(self.label_embed)
            if intermediates is not None:
                intermediates["wordvec_proj_out_prerelu"] = projected
            return F.relu(projected).unsqueeze(0).expand(batch, -1, -1)
        arch = self.architecture
        cls_token = image_embeds[:, 0, :]
        cls_token = cls_token / cls_token.norm(dim=-1, keepdim=True)
        description_logits = (self.reweight_scale.exp() * cls_token) @ self.label_embed.t()
        description_logits = description_logits.view(batch, arch.num_tags, arch.descriptions_per_tag)
        weights = description_logits.softmax(dim=2)
        descriptions = self.label_embed.view(arch.num_tags, arch.descriptions_per_tag, arch.label_embed_width)
        reweighted = torch.einsum("bnk,nkd->bnd", weights, descriptions.to(weights.dtype))
        projected = self.wordvec_proj(reweighted)
        if intermediates is not None:
            intermediates["description_logits"] = description_logits
            intermediates["description_weights"] = weights
            intermediates["label_embed_reweighted"] = reweighted
            intermediates["wordvec_proj_out_prerelu"] = projected
        return F.relu(projected)

    def forward_logits(
        self, pixel_values: torch.Tensor, intermediates: dict[str, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """(B, 3, S, S) normalised pixels -> (B, num_tags) pre-sigmoid logits.

        When ``intermediates`` is a dict it receives the tensors the reference npz stores
        (``swin_out_with_avg_token``, ``image_embeds``, ``label_queries``, ``tagging_layer*``,
        ``tagging_embed`` ...), for tests.
        """
        size = self.architecture.image_size
        if pixel_values.ndim != 4 or tuple(pixel_values.shape[1:]) != (self.architecture.swin.in_chans, size, size):
            raise ValueError(f"pixel_values must be (B, 3, {size}, {size}), got {tuple(pixel_values.shape)}")
        encoded = self.visual_encoder(pixel_values)
        image_embeds = self.image_proj(encoded)
        queries = self.label_queries(image_embeds, intermediates)
        tagging_embed = self.tagging_head(queries, image_embeds, intermediates)
        logits = self.fc(tagging_embed).squeeze(-1)
        if intermediates is not None:
            intermediates["swin_out_with_avg_token"] = encoded
            intermediates["image_embeds"] = image_embeds
            intermediates["label_queries"] = queries
            intermediates["tagging_embed"] = tagging_embed
        return logits

    forward = forward_logits

    def buffer_names(self) -> set[str]:
        """State-dict names of the computed buffers (recomputed, never taken from a checkpoint)."""
        return {name for name, _ in self.named_buffers()}
