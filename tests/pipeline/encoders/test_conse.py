"""EfficientNet-Lite0 features and dense ConSE with the shipped weights, and the text encoder lookup."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from pydantic import TypeAdapter, ValidationError
from skimage import data

from service.errors import InvalidInput, ModelUnavailable
from service.pipeline.encoders import (
    CONSE_NAME,
    ConSEConfig,
    ConSEEncoder,
    DenseEncoderConfig,
    EfficientNetBackbone,
    EfficientNetBackboneSpec,
    EfficientNetConfig,
    VisionLanguageConfig,
    build_encoders,
    pool_masks,
    text_encoder_for,
)
from service.pipeline.encoders.conse import imagenet_labels, label_embeddings
from service.pipeline.protocols import DenseEncoder, TextEncoder, VisionLanguageEncoder

QUERIES = ["a cat", "a cup of coffee", "a rocket", "a person", "a table"]


@pytest.fixture(scope="module", autouse=True)
def _two_threads() -> None:
    torch.set_num_threads(2)


@pytest.fixture(scope="module")
def pair() -> tuple[DenseEncoder, ConSEEncoder]:
    # The user cache, as in production: the label embeddings are computed once per machine.
    dense, semantic = build_encoders(EfficientNetConfig(), ConSEConfig())
    assert isinstance(semantic, ConSEEncoder)
    return dense, semantic


def _whole(img: np.ndarray) -> np.ndarray:
    return np.ones((1, *img.shape[:2]), bool)


def test_labels_are_imagenet_in_classifier_order() -> None:
    labels = imagenet_labels()
    assert len(labels) == 1000
    assert labels[0] == "tench, Tinca tinca"
    assert labels[281] == "tabby, tabby cat"
    assert labels[504] == "coffee mug"
    assert labels[967] == "espresso"
    assert labels[999].startswith("toilet tissue")


def test_feature_map_golden_values() -> None:
    """Shipped weights, fixed photo: shape and statistics of the 1280-channel map are stable."""
    backbone = EfficientNetBackbone(EfficientNetBackboneSpec())
    img = data.chelsea()  # 300 x 451
    feats = backbone.features(img).numpy()
    assert feats.shape == (1280, 10, 15)
    assert float(feats.mean()) == pytest.approx(0.093627, rel=2e-3)
    assert float(feats.std()) == pytest.approx(0.532544, rel=2e-3)
    assert float(feats.max()) == pytest.approx(6.0, abs=1e-4)  # ReLU6
    assert float(np.linalg.norm(feats[:, 4, 7])) == pytest.approx(15.572, rel=2e-3)
    probs = backbone.class_probabilities(backbone.features(img)).numpy().reshape(-1, 1000).mean(0)
    assert list(np.argsort(-probs)[:3]) == [285, 282, 281]  # Egyptian cat, tiger cat, tabby
    assert float(probs[285]) == pytest.approx(0.18673, rel=5e-3)
    assert backbone.passes == 1  # the second call reused the cached pass


def test_output_stride_16_doubles_the_grid() -> None:
    backbone = EfficientNetBackbone(EfficientNetBackboneSpec(output_stride=16))
    feats = backbone.features(np.zeros((96, 160, 3), np.uint8))
    assert tuple(feats.shape) == (1280, 6, 10)
    probs = backbone.class_probabilities(backbone.features(data.chelsea())).numpy().reshape(-1, 1000).mean(0)
    assert int(np.argmax(probs)) in (281, 282, 285)  # still a cat with dilated weights


def test_conse_ranks_the_right_query_first(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    _, conse = pair
    text = conse.text_encoder().encode_text(QUERIES)
    for img, expected in ((data.chelsea(), "a cat"), (data.coffee(), "a cup of coffee")):
        emb = conse.pool(conse.encode(img), _whole(img))
        assert emb.shape == (1, 384)
        assert float(np.linalg.norm(emb[0])) == pytest.approx(1.0, abs=1e-5)
        scores = text @ emb[0]
        ranked = [QUERIES[i] for i in np.argsort(-scores)]
        assert ranked[0] == expected, dict(zip(QUERIES, scores.round(3), strict=True))
        assert scores.max() - np.sort(scores)[-2] > 0.1


def test_masks_select_their_region(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    """Cat on the left, coffee on the right: each half's mask ranks its own object first."""
    _, conse = pair
    left = cv2.resize(data.chelsea(), (320, 240), interpolation=cv2.INTER_AREA)
    right = cv2.resize(data.coffee(), (320, 240), interpolation=cv2.INTER_AREA)
    img = np.concatenate([left, right], axis=1)
    masks = np.zeros((3, 240, 640), bool)
    masks[0, :, :320] = True
    masks[1, :, 320:] = True  # masks[2] stays empty
    emb = conse.pool(conse.encode(img), masks, weights=np.array([1.0, 0.5, 0.0]))
    text = conse.text_encoder().encode_text(QUERIES)
    assert QUERIES[int(np.argmax(text @ emb[0]))] == "a cat"
    assert QUERIES[int(np.argmax(text @ emb[1]))] == "a cup of coffee"
    assert np.all(emb[2] == 0.0)


def test_top_1_is_the_label_embedding(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    _, conse = pair
    top1 = ConSEEncoder(conse.backbone, conse.text_encoder(), conse.label_embeddings, top_k=1)
    img = data.chelsea()
    fmap = top1.encode(img)
    emb = top1.pool(fmap, _whole(img))[0]
    label = int(np.argmax(top1.mask_probabilities(fmap, _whole(img))[0]))
    np.testing.assert_allclose(
        emb, conse.label_embeddings[label] / np.linalg.norm(conse.label_embeddings[label]), atol=1e-6
    )


def test_one_backbone_pass_per_frame(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    dense, conse = pair
    assert dense.backbone is conse.backbone  # type: ignore[attr-defined]
    before = conse.backbone.passes
    img = np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    dmap = dense.encode(img)
    smap = conse.encode(img)
    assert conse.backbone.passes == before + 1
    assert dmap.features.shape == (3, 4, 1280)
    assert smap.features.shape == (3, 4, 1000)
    np.testing.assert_allclose(smap.features.sum(-1), 1.0, atol=1e-5)
    dense.encode(img.copy())  # a new image array is a new frame
    assert conse.backbone.passes == before + 2


def test_encoders_satisfy_the_protocols(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    dense, conse = pair
    assert isinstance(dense, DenseEncoder) and dense.dim == 1280
    assert isinstance(conse, VisionLanguageEncoder) and conse.dim == 384 and conse.name == CONSE_NAME
    assert isinstance(conse.text_encoder(), TextEncoder)


def test_dense_pooling_is_normalised_and_local(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    dense, _ = pair
    img = np.concatenate([data.chelsea()[:, :448], data.coffee()[:300, :448]], axis=1)  # 300 x 896
    fmap = dense.encode(img)
    masks = np.zeros((3, 300, 896), bool)
    masks[0, 50:250, 50:400] = True
    masks[1, 50:250, 500:850] = True
    masks[2, 60:240, 60:390] = True  # nearly the same region as mask 0
    desc = pool_masks(fmap.features, masks)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    assert desc[0] @ desc[2] > 0.95
    assert desc[0] @ desc[1] < desc[0] @ desc[2] - 0.1


def test_text_encoder_for_matches_the_encoder(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    _, conse = pair
    text = text_encoder_for(CONSE_NAME)
    assert text.name == conse.name and text.dim == conse.dim
    emb = text.encode_text(["a cat", "a red mug"])
    assert emb.shape == (2, 384) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(emb, conse.text_encoder().encode_text(["a cat", "a red mug"]), atol=1e-5)
    assert text.encode_text([]).shape == (0, 384)
    with pytest.raises(InvalidInput):
        text.encode_text("a cat")  # type: ignore[arg-type]


def test_text_encoder_for_rejects_unknown_names_and_options() -> None:
    with pytest.raises(InvalidInput, match="unknown encoder"):
        text_encoder_for("clip-of-my-dreams")
    with pytest.raises(InvalidInput, match="unknown options"):
        text_encoder_for(CONSE_NAME, model_path="/nowhere")


class _CountingText:
    """Stands in for the sentence model where only the caching around it is under test."""

    def __init__(self) -> None:
        self.calls = 0

    def encode_text(self, texts: list[str]) -> np.ndarray:
        self.calls += 1
        rows = np.random.default_rng(len(texts)).normal(size=(len(texts), 384)).astype(np.float32)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_label_embeddings_are_cached(tmp_path: Path) -> None:
    text = _CountingText()
    first = label_embeddings(text, tmp_path)  # type: ignore[arg-type]
    assert first.shape == (1000, 384) and text.calls == 1
    files = list((tmp_path / "conse").glob("labels-*.npy"))
    assert len(files) == 1
    np.testing.assert_array_equal(label_embeddings(text, tmp_path), first)  # type: ignore[arg-type]
    assert text.calls == 1  # served from the file
    files[0].write_bytes(b"not an npy file")  # a damaged cache is recomputed and rewritten
    np.testing.assert_array_equal(label_embeddings(text, tmp_path), first)  # type: ignore[arg-type]
    assert text.calls == 2
    np.testing.assert_array_equal(np.load(files[0]), first)


def test_shipped_label_embeddings_are_the_sentence_model_s(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    _, conse = pair
    labels = imagenet_labels()
    some = [0, 281, 504, 967, 999]
    fresh = conse.text_encoder().encode_text([labels[i] for i in some])
    np.testing.assert_allclose(conse.label_embeddings[some], fresh, atol=1e-5)


def test_bad_images_are_rejected_or_handled(pair: tuple[DenseEncoder, ConSEEncoder]) -> None:
    dense, conse = pair
    with pytest.raises(InvalidInput, match="uint8"):
        dense.encode(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(InvalidInput, match=r"\(H, W, 3\)"):
        conse.encode(np.zeros((8, 8), np.uint8))
    tiny = conse.encode(np.zeros((1, 1, 3), np.uint8))
    assert tiny.features.shape == (1, 1, 1000)
    black = np.zeros((64, 64, 3), np.uint8)
    emb = conse.pool(conse.encode(black), _whole(black))
    assert np.all(np.isfinite(emb)) and float(np.linalg.norm(emb)) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(InvalidInput, match="weights"):
        conse.pool(conse.encode(black), _whole(black), weights=np.ones(3))


def test_missing_weights_say_what_to_configure(tmp_path: Path) -> None:
    with pytest.raises(ModelUnavailable, match="weights_path"):
        EfficientNetBackbone(EfficientNetBackboneSpec(weights_path=tmp_path / "missing.pth"))
    bad = tmp_path / "bad.pth"
    torch.save({"not": torch.zeros(1)}, bad)
    with pytest.raises(ModelUnavailable, match="not an EfficientNet-Lite0 state dict"):
        EfficientNetBackbone(EfficientNetBackboneSpec(weights_path=bad))
    # A user's file in torch's legacy format is not read with the full unpickler (only the shipped one is).
    legacy = tmp_path / "legacy.pth"
    torch.save({"x": torch.zeros(1)}, legacy, _use_new_zipfile_serialization=False)
    with pytest.raises(ModelUnavailable, match="not an EfficientNet-Lite0 state dict"):
        EfficientNetBackbone(EfficientNetBackboneSpec(weights_path=legacy))


def test_configs_are_chosen_by_type() -> None:
    dense = TypeAdapter(DenseEncoderConfig).validate_python(
        {"type": "efficientnet", "backbone": {"output_stride": 16}}
    )
    assert isinstance(dense, EfficientNetConfig) and dense.backbone.output_stride == 16
    vl = TypeAdapter(VisionLanguageConfig).validate_python({"type": "conse", "top_k": 3})
    assert isinstance(vl, ConSEConfig) and vl.top_k == 3
    with pytest.raises(ValidationError):
        TypeAdapter(VisionLanguageConfig).validate_python({"type": "clip-of-my-dreams"})
    with pytest.raises(ValidationError):
        TypeAdapter(DenseEncoderConfig).validate_python(
            {"type": "efficientnet", "backbone": {"output_stride": 8}}
        )
    with pytest.raises(InvalidInput, match="shared backbone"):
        ConSEConfig(backbone=EfficientNetBackboneSpec(output_stride=16)).build(
            backbone=EfficientNetBackbone(EfficientNetBackboneSpec())
        )


def test_crop_features_classify_each_mask_s_own_crop() -> None:
    """Cat on the left, coffee on the right: each half's crop (and its mix with the dense probabilities)
    ranks its own object first, both crops in one batched pass."""
    _, conse = build_encoders(EfficientNetConfig(), ConSEConfig(features="mix"))
    assert isinstance(conse, ConSEEncoder)
    left = cv2.resize(data.chelsea(), (320, 240), interpolation=cv2.INTER_AREA)
    right = cv2.resize(data.coffee(), (320, 240), interpolation=cv2.INTER_AREA)
    img = np.concatenate([left, right], axis=1)
    masks = np.zeros((3, 240, 640), bool)
    masks[0, :, :320] = True
    masks[1, :, 320:] = True  # masks[2] stays empty
    fmap = conse.encode(img)
    passes = conse.backbone.passes
    emb = conse.pool(fmap, masks)
    assert conse.backbone.passes == passes + 1  # both crops in one batch
    text = conse.text_encoder().encode_text(QUERIES)
    assert QUERIES[int(np.argmax(text @ emb[0]))] == "a cat"
    assert QUERIES[int(np.argmax(text @ emb[1]))] == "a cup of coffee"
    assert np.all(emb[2] == 0.0)
    probs = conse.crop_probabilities(img, masks)
    np.testing.assert_allclose(probs[:2].sum(axis=1), 1.0, atol=1e-4)
    labels = imagenet_labels()
    assert (
        labels[int(np.argmax(probs[0]))] == "Egyptian cat" and labels[int(np.argmax(probs[1]))] == "espresso"
    )
    with pytest.raises(InvalidInput, match="last encode"):
        conse.pool(conse.encode(img[:, :320].copy()) and fmap, masks)
