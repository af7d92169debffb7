"""Randomly initialised checkpoints of the paper preset's real architectures, for latency benchmarks.

None of DINOv2, CLIP, SAM or FastSAM ships in a package, and compute does not depend on the weights, so a
benchmark of the ``paper`` preset writes these checkpoints once and loads them through the same configs
(``DinoV2Config``, ``MaskCLIPConfig``, ``SamConfig``, ``FastSamConfig``) as real weights:

- DINOv2 ViT-S/14 (``facebook/dinov2-small``: 384 wide, 12 blocks, 6 heads);
- CLIP ViT-B/16 (``openai/clip-vit-base-patch16``: vision 768 x 12, text 512 x 12, projection 512) with a
  word-level tokenizer (the embeddings are random anyway; CLIP's BPE files do not ship anywhere here);
- SAM ViT-B (``facebook/sam-vit-base``: 768 wide, 12 blocks, global attention at 2, 5, 8, 11; 1024 input);
- FastSAM-s (YOLOv8-s segmentation, one class), only when ultralytics is installed.

``tiny=True`` writes the same kinds of checkpoints at toy sizes (the tests use it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

_WORDS = 1000


@dataclass(frozen=True)
class RandomCheckpoints:
    """Where each checkpoint was written; ``fastsam`` is ``None`` without ultralytics."""

    dinov2: Path
    clip: Path
    sam: Path
    fastsam: Path | None


def _tokenizer(vocab_words: int):  # type: ignore[no-untyped-def]
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {f"w{i}": i for i in range(vocab_words)}
    vocab |= {"[UNK]": vocab_words, "<|startoftext|>": vocab_words + 1, "<|endoftext|>": vocab_words + 2}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(
        single="<|startoftext|> $A <|endoftext|>",
        special_tokens=[("<|startoftext|>", vocab_words + 1), ("<|endoftext|>", vocab_words + 2)],
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<|startoftext|>",
        eos_token="<|endoftext|>",
        pad_token="<|endoftext|>",
        unk_token="[UNK]",
    )


def write_dinov2(path: Path, tiny: bool = False) -> Path:
    from transformers import Dinov2Config, Dinov2Model

    if tiny:
        cfg = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2)
    else:
        cfg = Dinov2Config(
            hidden_size=384,
            num_hidden_layers=12,
            num_attention_heads=6,
            mlp_ratio=4,
            patch_size=14,
            image_size=518,
        )
    Dinov2Model(cfg).eval().save_pretrained(path)
    return path


def write_clip(path: Path, tiny: bool = False) -> Path:
    from transformers import CLIPConfig, CLIPModel, CLIPTextConfig, CLIPVisionConfig

    words = 20 if tiny else _WORDS
    if tiny:
        text = CLIPTextConfig(
            vocab_size=words + 3, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
            max_position_embeddings=16, bos_token_id=words + 1, eos_token_id=words + 2, pad_token_id=words + 2,
        )  # fmt: skip
        vision = CLIPVisionConfig(
            hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=2, image_size=32,
            patch_size=8,
        )  # fmt: skip
        projection = 16
    else:
        text = CLIPTextConfig(
            vocab_size=49408, hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8,
            max_position_embeddings=77, bos_token_id=words + 1, eos_token_id=words + 2, pad_token_id=words + 2,
        )  # fmt: skip
        vision = CLIPVisionConfig(
            hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12, image_size=224,
            patch_size=16,
        )  # fmt: skip
        projection = 512
    config = CLIPConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), projection_dim=projection)
    CLIPModel(config).eval().save_pretrained(path)
    _tokenizer(words).save_pretrained(path)
    return path


def write_sam(path: Path, tiny: bool = False) -> Path:
    from transformers import SamConfig as HFSamConfig
    from transformers import SamMaskDecoderConfig, SamModel, SamPromptEncoderConfig, SamVisionConfig

    if tiny:
        config = HFSamConfig(
            vision_config=SamVisionConfig(
                hidden_size=32, output_channels=16, num_hidden_layers=2, num_attention_heads=2, image_size=64,
                patch_size=16, window_size=2, global_attn_indexes=[1], num_pos_feats=8, mlp_dim=64,
            ).to_dict(),
            prompt_encoder_config=SamPromptEncoderConfig(
                hidden_size=16, image_size=64, patch_size=16, mask_input_channels=4
            ).to_dict(),
            mask_decoder_config=SamMaskDecoderConfig(
                hidden_size=16, mlp_dim=32, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=16
            ).to_dict(),
        )  # fmt: skip
    else:
        config = HFSamConfig()  # the defaults are SAM ViT-B
    SamModel(config).eval().save_pretrained(path)
    return path


def write_fastsam(path: Path, tiny: bool = False) -> Path | None:
    """A YOLOv8-s (or, tiny, 1/16-width) segmentation checkpoint with one class; ``None`` without ultralytics."""
    try:
        import ultralytics
    except ImportError:
        return None
    src = Path(ultralytics.__file__).parent / "cfg" / "models" / "v8" / "yolov8-seg.yaml"
    text = src.read_text().replace("nc: 80", "nc: 1")
    scale = "  t: [0.33, 0.0625, 128]" if tiny else "  s: [0.33, 0.50, 1024]"
    # Keeping only the chosen scale makes ultralytics build that one without a scale suffix in the name.
    lines = [ln for ln in text.splitlines() if not ln.startswith(("  n:", "  s:", "  m:", "  l:", "  x:"))]
    at = next(i for i, ln in enumerate(lines) if ln.startswith("scales:")) + 1
    lines.insert(at, scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    yaml = path.with_suffix(".yaml")
    yaml.write_text("\n".join(lines) + "\n")
    ultralytics.YOLO(str(yaml), task="segment").save(str(path))
    return path


def write_random_checkpoints(directory: Path, tiny: bool = False, seed: int = 0) -> RandomCheckpoints:
    """Writes the four checkpoints under ``directory`` (about 1.2 GB at full size) and says where."""
    import torch

    torch.manual_seed(seed)
    directory.mkdir(parents=True, exist_ok=True)
    return RandomCheckpoints(
        dinov2=write_dinov2(directory / "dinov2-vits14-random", tiny),
        clip=write_clip(directory / "clip-vit-b16-random", tiny),
        sam=write_sam(directory / "sam-vit-b-random", tiny),
        fastsam=write_fastsam(directory / "fastsam-s-random.pt", tiny),
    )
