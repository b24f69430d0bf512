"""``RamTagger`` / ``RamPlusTagger``: the paper's taggers behind tagmap's ``Tagger`` interface.

Preprocessing is upstream's ``get_transform(size)`` rebuilt from image data: RGB, PIL bilinear
resize to (size, size) ignoring the aspect ratio (PIL antialiases when it shrinks), ToTensor
(/255, HWC -> CHW) and ImageNet mean/std. A tag fires when sigmoid(logit) > its threshold, strictly;
its confidence is that sigmoid. Tags come back in tag-list order (upstream's ``generate_tag``).

On CUDA the forward pass runs under autocast (bfloat16 where the GPU supports it, else float16),
logits are cast back to float32 before the sigmoid; on CPU everything is float32. Decisions near a
threshold can flip under autocast (logits move by about 2e-3 in fp16, 2e-2 in bf16).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from tagmap.errors import InputError
from tagmap.names import tag_name
from tagmap.resources import shipped_ram_vocabulary
from tagmap.taggers.base import Tagger, TaggerInput, TagList
from tagmap.taggers.ram.checkpoint import build_and_load, checkpoint_kind, read_checkpoint, wrong_tagger_message
from tagmap.taggers.ram.model import DEFAULT_THRESHOLD, RamArchitecture, RamModel

LOG = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def read_tag_list(path: str | Path) -> list[str]:
    """One tag per line, UTF-8, in logit order (``ram_tag_list.txt``; read as upstream: splitlines)."""
    path = Path(path)
    try:
        tags = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError as exc:
        raise InputError(f"{path}: tag list not found; pass ram_tag_list.txt (one tag per line) to --tag-list") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the tag list as UTF-8 text ({exc}); pass ram_tag_list.txt") from exc
    if not tags:
        raise InputError(f"{path}: the tag list is empty; pass ram_tag_list.txt (one tag per line)")
    return [tag_name(t, f"{path}: line {i + 1}", "fix that line of the tag list") for i, t in enumerate(tags)]


def read_thresholds(path: str | Path) -> list[float]:
    """One float per line, same order as the tag list (``ram_tag_list_threshold.txt``)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError as exc:
        raise InputError(
            f"{path}: thresholds file not found; pass ram_tag_list_threshold.txt (one float per line) to --thresholds"
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the thresholds file ({exc}); pass ram_tag_list_threshold.txt") from exc
    values = []
    for number, line in enumerate(lines, start=1):
        try:
            values.append(float(line))
        except ValueError as exc:
            raise InputError(
                f"{path}:{number}: {line!r} is not a number; the thresholds file holds one float per line"
            ) from exc
    return values


def preprocess_image(image: np.ndarray, size: int) -> torch.Tensor:
    """uint8 RGB (H, W, 3) -> float32 (3, size, size), exactly as upstream's ``get_transform(size)``."""
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise ValueError(f"expected a uint8 RGB image (H, W, 3), got {array.dtype} {array.shape}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    resized = Image.fromarray(array).convert("RGB").resize((size, size), Image.Resampling.BILINEAR)
    tensor = torch.from_numpy(np.array(resized, dtype=np.uint8)).permute(2, 0, 1).contiguous().float().div(255)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)
    return tensor.sub(mean).div(std)


def preprocess_batch(images: Sequence[np.ndarray], size: int) -> torch.Tensor:
    """Stack ``preprocess_image`` of each image: (B, 3, size, size)."""
    return torch.stack([preprocess_image(image, size) for image in images])


class _RamTaggerBase(Tagger):
    """Shared constructor and inference of RAM and RAM++ (``plus`` picks the model)."""

    plus: ClassVar[bool] = False
    OPTION_KEYWORDS: ClassVar[dict[str, str]] = {
        "tagger_model": "model",
        "tagger_checkpoint": "checkpoint",
        "tagger_config": "model_config",
        "tag_list": "tag_list",
        "thresholds": "thresholds",
        "batch_size": "batch_size",
        "tagger_device": "device",
    }
    uses_model_store: ClassVar[bool] = True

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        model_config: str | Path | None = None,
        tag_list: str | Path | None = None,
        thresholds: str | Path | None = None,
        device: str | None = "cpu",
        batch_size: int | None = 8,
        autocast: bool = True,
        model: str | None = None,
        model_info: dict | None = None,
    ) -> None:
        super().__init__(device=device or "cpu")
        batch_size = 8 if batch_size is None else int(batch_size)
        self.model_info = model_info
        if checkpoint is None:
            # a registered model's files come from the model store's factory (the tagger does not
            # know the store): create_tagger / tagmap.models.registered_files
            raise InputError(
                f"the {self.name} tagger needs a checkpoint: pass checkpoint=PATH (--tagger-checkpoint), or "
                f"create_tagger({self.name!r}, model=NAME) for a model registered with `tagmap models`"
            )
        if model_config is None and tag_list is None and thresholds is None:
            # an explicit full-size checkpoint: the official tag list and thresholds shipped in data/
            tag_list, thresholds = shipped_ram_vocabulary()
        if batch_size < 1:
            raise InputError(f"batch_size must be at least 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.use_autocast = bool(autocast)
        self.checkpoint_path = str(checkpoint)
        self.model_config_path = str(model_config) if model_config is not None else None

        architecture, tags, threshold_values = self._architecture_and_vocabulary(model_config, tag_list, thresholds)
        self.architecture = architecture
        self.tags = tags
        self.thresholds = torch.tensor(threshold_values, dtype=torch.float32)

        state_dict = read_checkpoint(checkpoint)
        wrong = wrong_tagger_message(checkpoint, checkpoint_kind(state_dict), self.name)
        if wrong:
            raise InputError(wrong)
        if "label_embed" in state_dict and state_dict["label_embed"].shape[0] != architecture.label_embed_rows:
            rows = state_dict["label_embed"].shape[0]
            per_tag = f" ({architecture.descriptions_per_tag} descriptions per tag)" if self.plus else ""
            raise InputError(
                f"{checkpoint}: label_embed has {rows} rows but {len(tags)} tags{per_tag} need "
                f"{architecture.label_embed_rows}; pass the tag list that belongs to this checkpoint, "
                "or use the other tagger (ram vs ram_plus)"
            )
        network, self.load_report = build_and_load(architecture, state_dict, checkpoint)
        del state_dict
        self.model: RamModel = network.to(self.device)

    @classmethod
    def _architecture_and_vocabulary(
        cls, model_config: str | Path | None, tag_list: str | Path | None, thresholds: str | Path | None
    ) -> tuple[RamArchitecture, list[str], list[float]]:
        """The sizes to build, the tag names and one threshold per tag.

        With a model config: its sizes, and its tags / thresholds unless files are given. Without:
        the official full size, with the tag list and thresholds files both required.
        """
        tags: list[str] | None = read_tag_list(tag_list) if tag_list is not None else None
        values: list[float] | None = read_thresholds(thresholds) if thresholds is not None else None
        if model_config is not None:
            architecture, config = RamArchitecture.from_config_json(model_config)
            if architecture.plus != cls.plus:
                other = "ram_plus" if architecture.plus else "ram"
                raise InputError(
                    f"{model_config}: is a {'RAM++' if architecture.plus else 'RAM'} config but the {cls.name} "
                    f"tagger was chosen; use --tagger {other}"
                )
            if tags is None and config.get("tags") is not None:
                where = f'{model_config}: "tags"'
                tags = [tag_name(t, f"{where}[{i}]", "fix the config") for i, t in enumerate(config["tags"])]
            if values is None and config.get("thresholds") is not None:
                values = [float(v) for v in config["thresholds"]]
            if tags is None:
                raise InputError(f"{model_config}: has no 'tags'; pass --tag-list TXT")
            if len(tags) != architecture.num_tags:
                raise InputError(
                    f"{tag_list or model_config}: {len(tags)} tags but the config's model has "
                    f"{architecture.num_tags}; pass the tag list that belongs to the checkpoint"
                )
        else:
            if tags is None or values is None:
                raise InputError(
                    f"the full-size {'RAM++' if cls.plus else 'RAM'} model needs --tag-list ram_tag_list.txt and "
                    "--thresholds ram_tag_list_threshold.txt (the files distributed with the checkpoint), "
                    "or --model-config JSON"
                )
            architecture = RamArchitecture.full_size(num_tags=len(tags), plus=cls.plus)
        values = values or []
        if len(values) > len(tags):
            raise InputError(
                f"{thresholds or model_config}: {len(values)} thresholds for {len(tags)} tags; "
                "pass the thresholds file that belongs to the tag list"
            )
        if len(values) < len(tags):
            # Upstream starts every tag at 0.68 and overwrites line by line from the threshold file.
            LOG.warning(
                "%s: %d thresholds for %d tags; the rest use %.2f as upstream does",
                thresholds or model_config,
                len(values),
                len(tags),
                DEFAULT_THRESHOLD,
            )
        return architecture, tags, values + [DEFAULT_THRESHOLD] * (len(tags) - len(values))

    @property
    def vocabulary(self) -> list[str]:
        return list(self.tags)

    @property
    def image_size(self) -> int:
        return self.architecture.image_size

    def preprocess(self, inputs: Sequence[TaggerInput]) -> torch.Tensor:
        """The model input for a batch of images (B, 3, S, S), float32 on CPU."""
        try:
            return preprocess_batch([item.image for item in inputs], self.image_size)
        except ValueError as exc:
            bad = next((item.path for item in inputs if np.asarray(item.image).dtype != np.uint8), None)
            raise InputError(f"{bad or 'image'}: {exc}; pass 8-bit RGB images") from exc

    @torch.inference_mode()
    def forward_logits(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) preprocessed pixels -> (B, num_tags) float32 logits on CPU."""
        pixel_values = pixel_values.to(self.device)
        device_type = torch.device(self.device).type
        if device_type == "cuda" and self.use_autocast:
            dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            with torch.autocast(device_type="cuda", dtype=dtype):
                logits = self.model.forward_logits(pixel_values)
        else:
            logits = self.model.forward_logits(pixel_values.float())
        return logits.float().cpu()

    def tags_from_logits(self, logits: torch.Tensor) -> list[TagList]:
        """Per row: (tag, sigmoid) for every tag whose sigmoid exceeds its threshold, list order."""
        probs = torch.sigmoid(logits.float())
        fired = probs > self.thresholds
        results: list[TagList] = []
        for row_probs, row_fired in zip(probs.numpy(), fired.numpy()):
            indices = np.flatnonzero(row_fired)
            results.append([(self.tags[i], float(row_probs[i])) for i in indices])
        return results

    def tag_batch(self, inputs: Sequence[TaggerInput]) -> list[TagList]:
        """Tag images in chunks of ``batch_size``; one list of (tag, confidence) per input."""
        results: list[TagList] = []
        starts = range(0, len(inputs), self.batch_size)
        for start in tqdm(starts, desc=self.name, unit="batch", file=sys.stderr, disable=len(starts) <= 1):
            chunk = inputs[start : start + self.batch_size]
            results.extend(self.tags_from_logits(self.forward_logits(self.preprocess(chunk))))
        return results

    def describe(self) -> dict:
        description = super().describe()
        description.update(
            {
                "checkpoint": self.checkpoint_path,
                "model_config": self.model_config_path,
                "image_size": self.image_size,
                "num_tags": len(self.tags),
                "batch_size": self.batch_size,
                "autocast": self.use_autocast and torch.device(self.device).type == "cuda",
                "ignored_captioning_keys": len(self.load_report.ignored_captioning),
                "model": self.model_info,
            }
        )
        return description


class RamTagger(_RamTaggerBase):
    """RAM (ram_swin_large_14m): Swin-L image tokens, 4585 label queries, cross-attention head."""

    name: ClassVar[str] = "ram"
    version: ClassVar[str] = "1"
    plus: ClassVar[bool] = False


class RamPlusTagger(_RamTaggerBase):
    """RAM++ (ram_plus_swin_large_14m): label queries re-weighted per image over 51 descriptions."""

    name: ClassVar[str] = "ram_plus"
    version: ClassVar[str] = "1"
    plus: ClassVar[bool] = True
