"""MaskCLIP + gated integration and the CLIP text encoder, on a tiny random CLIP saved by the test."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from pydantic import TypeAdapter

from service.errors import InvalidInput, ModelUnavailable
from service.pipeline.encoders import MaskCLIPConfig, VisionLanguageConfig, text_encoder_for
from service.pipeline.encoders.images import CLIP_MEAN, CLIP_STD, vit_input
from service.pipeline.protocols import FeatureMap, TextEncoder, VisionLanguageEncoder

WORDS = ["a", "cat", "cup", "of", "coffee", "rocket", "photo"]


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import CLIPConfig, CLIPModel, CLIPTextConfig, CLIPVisionConfig, PreTrainedTokenizerFast

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, "[UNK]": 2} | {w: i + 3 for i, w in enumerate(WORDS)}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(
        single="<|startoftext|> $A <|endoftext|>",
        special_tokens=[("<|startoftext|>", 0), ("<|endoftext|>", 1)],
    )
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<|startoftext|>",
        eos_token="<|endoftext|>",
        pad_token="<|endoftext|>",
        unk_token="[UNK]",
    )
    text = CLIPTextConfig(
        vocab_size=len(vocab),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        max_position_embeddings=16,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    vision = CLIPVisionConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=3,
        num_attention_heads=2,
        image_size=32,
        patch_size=8,
    )
    torch.manual_seed(0)
    model = CLIPModel(
        CLIPConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), projection_dim=16)
    )
    path = tmp_path_factory.mktemp("clip") / "tiny-clip"
    model.eval().save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def reference(tiny_clip: Path):  # type: ignore[no-untyped-def]
    from transformers import CLIPModel

    return CLIPModel.from_pretrained(tiny_clip).eval()


def _rgb() -> np.ndarray:
    return np.random.default_rng(5).integers(0, 256, (40, 56, 3), dtype=np.uint8)


def _encoder(path: Path, **kw: object):  # type: ignore[no-untyped-def]
    return MaskCLIPConfig(
        model_path=str(path), resolution=32, global_resolution=32, device="cpu", **kw
    ).build()


def test_patch_features_follow_the_value_path(tiny_clip: Path, reference) -> None:  # type: ignore[no-untyped-def]
    enc = _encoder(tiny_clip)
    assert isinstance(enc, VisionLanguageEncoder)
    assert enc.name == "maskclip-tiny-clip" and enc.dim == 16
    fmap = enc.encode(_rgb())
    # short side 40 -> 32 = 4 patches; long side 56 * 32 / 40 = 44.8 -> 6 patches
    assert fmap.features.shape == (4, 6, 16) and fmap.global_feature is not None

    vm = reference.vision_model
    last = vm.encoder.layers[-1]
    x = vit_input(_rgb(), (4, 6), 8, CLIP_MEAN, CLIP_STD, "cpu")
    with torch.inference_mode():
        h = vm(pixel_values=x, interpolate_pos_encoding=True, output_hidden_states=True).hidden_states[-2]
        v = F.linear(
            F.layer_norm(h, (32,), last.layer_norm1.weight, last.layer_norm1.bias, last.layer_norm1.eps),
            last.self_attn.v_proj.weight,
            last.self_attn.v_proj.bias,
        )
        v = F.linear(v, last.self_attn.out_proj.weight, last.self_attn.out_proj.bias)
        v = vm.post_layernorm(v)
        expected = (v @ reference.visual_projection.weight.T)[0, 1:].reshape(4, 6, 16).numpy()
        xg = vit_input(_rgb(), (4, 4), 8, CLIP_MEAN, CLIP_STD, "cpu")
        glob = reference.visual_projection(vm(pixel_values=xg).pooler_output)[0].numpy()
    np.testing.assert_allclose(fmap.features, expected, atol=1e-4)
    np.testing.assert_allclose(fmap.global_feature, glob, atol=1e-4)


def test_global_from_the_cls_token(tiny_clip: Path, reference) -> None:  # type: ignore[no-untyped-def]
    enc = MaskCLIPConfig(
        model_path=str(tiny_clip), resolution=32, global_resolution=None, device="cpu"
    ).build()
    fmap = enc.encode(_rgb())
    x = vit_input(_rgb(), (4, 6), 8, CLIP_MEAN, CLIP_STD, "cpu")
    with torch.inference_mode():
        pooled = reference.vision_model(pixel_values=x, interpolate_pos_encoding=True).pooler_output
        glob = reference.visual_projection(pooled)[0].numpy()
    np.testing.assert_allclose(fmap.global_feature, glob, atol=1e-4)


def test_gated_integration(tiny_clip: Path) -> None:
    rng = np.random.default_rng(0)
    g = rng.normal(size=16).astype(np.float32)
    feats = rng.normal(size=(2, 3, 16)).astype(np.float32)
    feats[0, 0] = 3.0 * g + 0.1 * feats[0, 0]  # a patch that agrees with the scene
    fmap = FeatureMap(features=feats, global_feature=g)
    masks = np.zeros((2, 20, 30), bool)
    masks[0] = True
    masks[1, :10, :10] = True  # exactly patch (0, 0)
    unit = feats / np.linalg.norm(feats, axis=-1, keepdims=True)
    gn = g / np.linalg.norm(g)

    off = _encoder(tiny_clip, gate=False).pool(fmap, masks)
    mean = unit.reshape(-1, 16).mean(0)
    np.testing.assert_allclose(off[0], mean / np.linalg.norm(mean), atol=1e-5)

    full = _encoder(tiny_clip, gate_max=1.0, gate_threshold=-10.0).pool(fmap, masks)
    np.testing.assert_allclose(full, np.stack([gn, gn]), atol=1e-4)

    enc = _encoder(tiny_clip, gate_threshold=0.25, gate_temperature=0.05, gate_max=0.5)
    gated = enc.gated(fmap)
    for i, j in [(0, 0), (1, 2)]:
        s = float(unit[i, j] @ gn)
        a = 0.5 / (1 + np.exp(-(s - 0.25) / 0.05))
        f = (1 - a) * unit[i, j] + a * gn
        np.testing.assert_allclose(gated[i, j], f / np.linalg.norm(f), atol=1e-5)
    assert gated[0, 0] @ gn > unit[0, 0] @ gn  # the agreeing patch moved towards the scene
    pooled = enc.pool(fmap, masks, weights=np.array([1.0, 1.0]))
    np.testing.assert_allclose(pooled[1], gated[0, 0], atol=1e-5)


def test_text_encoder_matches_the_checkpoint(tiny_clip: Path, reference) -> None:  # type: ignore[no-untyped-def]
    enc = _encoder(tiny_clip)
    text = enc.text_encoder()
    assert isinstance(text, TextEncoder) and text.name == enc.name and text.dim == 16
    emb = text.encode_text(["a cat", "a photo of a cup of coffee"])
    assert emb.shape == (2, 16)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    ids = torch.tensor([[0, 3, 4, 1, 1, 1, 1, 1], [0, 3, 9, 6, 3, 5, 6, 7]])
    ids = torch.cat([ids, torch.tensor([[1], [1]])], dim=1)
    mask = (torch.arange(9)[None] < torch.tensor([[4], [9]])).long()
    with torch.inference_mode():
        pooled = reference.text_model(input_ids=ids, attention_mask=mask).pooler_output
        ref = reference.text_projection(pooled).numpy()
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(emb, ref, atol=1e-5)

    lookup = text_encoder_for(enc.name, model_path=str(tiny_clip), device="cpu")
    assert lookup.name == enc.name
    np.testing.assert_allclose(lookup.encode_text(["a rocket"]), text.encode_text(["a rocket"]), atol=1e-6)


def test_lookup_errors(tmp_path: Path) -> None:
    with pytest.raises(ModelUnavailable, match="model_path"):
        text_encoder_for("maskclip-clip-vit-base-patch16")
    with pytest.raises(ModelUnavailable, match=r"MaskCLIPConfig\.model_path"):
        text_encoder_for("maskclip-clip-vit-base-patch16", model_path=str(tmp_path / "absent"))
    with pytest.raises(InvalidInput, match="unknown options"):
        text_encoder_for("maskclip-x", model_path="p", layer=3)
    with pytest.raises(ModelUnavailable):
        MaskCLIPConfig(model_path=str(tmp_path / "absent"), device="cpu").build()


def test_config_union_and_names(tiny_clip: Path) -> None:
    cfg = TypeAdapter(VisionLanguageConfig).validate_python(
        {"type": "maskclip", "model_path": "/m/clip-vit-b16/"}
    )
    assert isinstance(cfg, MaskCLIPConfig) and cfg.space_name == "maskclip-clip-vit-b16"
    named = MaskCLIPConfig(model_path=str(tiny_clip), name="maskclip-openai-b16", resolution=16, device="cpu")
    enc = named.build()
    assert enc.name == "maskclip-openai-b16" == enc.text_encoder().name
    with pytest.raises(InvalidInput):
        enc.encode(np.zeros((4, 4, 3), np.float64))  # type: ignore[arg-type]
