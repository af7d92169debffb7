"""Fixtures of the API tests: a small map committed through ``MapStore.commit_frame``, an app, a fake encoder."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from service.config import ApiSettings, Settings
from service.records import (
    FrameDelta,
    FrameInfo,
    Merge,
    ObjectDescription,
    ObjectState,
    Predicate,
    SegmentRecord,
)

E = 384
D = 16
VOXEL = 0.05
CONCEPTS = ("mug", "table", "chair", "lamp")


def concept_vectors(seed: int = 7) -> dict[str, np.ndarray]:
    """Orthonormal unit vectors, one per concept, so that expected rankings are exact."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((E, len(CONCEPTS))))
    return {c: q[:, i].astype(np.float32) for i, c in enumerate(CONCEPTS)}


class FakeTextEncoder:
    """A text encoder whose space is the concept vectors: a text maps to the concept words it contains."""

    def __init__(self, name: str = "test-encoder", dim: int = E) -> None:
        self.name = name
        self.dim = dim
        self.vectors = concept_vectors()
        self.calls = 0

    def encode_text(self, texts: list[str]) -> np.ndarray:
        self.calls += 1
        out = np.zeros((len(texts), self.dim), dtype=np.float32)
        for i, t in enumerate(texts):
            for c, v in self.vectors.items():
                if c in t.lower():
                    out[i, : len(v)] += v[: self.dim]
            if not out[i].any():
                out[i, -1] = 1.0
        return out / np.linalg.norm(out, axis=1, keepdims=True)


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / np.linalg.norm(v)).astype(np.float32)


def _obj(
    oid: str,
    frame: int,
    centroid: tuple[float, float, float],
    emb: np.ndarray,
    cells: int,
    *,
    first: int | None = None,
    n_obs: int = 1,
    retired: int | None = None,
) -> ObjectState:
    c = np.asarray(centroid, dtype=np.float32)
    base = np.floor(c / VOXEL).astype(np.int32)
    vox = base + np.stack([np.arange(cells), np.zeros(cells), np.zeros(cells)], 1).astype(np.int32)
    return ObjectState(
        id=oid,
        first_frame=frame if first is None else first,
        last_frame=frame,
        n_obs=n_obs,
        weight=float(n_obs),
        centroid=c,
        bbox_min=c - 0.1,
        bbox_max=c + 0.1,
        descriptor=np.zeros(11, dtype=np.float32),
        dense=_unit(np.ones(D)),
        semantic=emb,
        voxels=vox,
        retired_frame=retired,
    )


def segment_of(map_id: str, frame: int, j: int, o: ObjectState, n_points: int | None = None) -> SegmentRecord:
    """Segment ``j`` of ``frame`` observing ``o`` with its geometry and features (``n_points``: 100 + j)."""
    return SegmentRecord(
        id=f"{map_id}:F{frame}:S{j}",
        object_id=o.id,
        centroid=o.centroid,
        bbox_min=o.bbox_min,
        bbox_max=o.bbox_max,
        descriptor=o.descriptor,
        n_points=100 + j if n_points is None else n_points,
        view_score=0.5,
        pixel_box=(0, 0, 10, 10),
        dense=o.dense,
        semantic=o.semantic,
        voxels=o.voxels,
    )


def about(o: ObjectState, label: str, kind: str = "object") -> ObjectDescription:
    """A description of ``o`` as the worker writes it: ``label`` first (cosine 1), then the other concepts (0)."""
    others = tuple(c for c in CONCEPTS if c != label)
    lo, hi = o.bbox_min, o.bbox_max
    side = [float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2] - lo[2])]
    return ObjectDescription(
        object_id=o.id,
        labels=(label, *others[:2]),
        label_scores=(1.0, 0.0, 0.0),
        vocabulary="custom",
        kind=kind,
        size=(side[0], side[1], side[2]),
        bottom=float(lo[2]),
        top=float(hi[2]),
    )


def _info(frame: int) -> FrameInfo:
    T = np.eye(4)
    T[0, 3] = 0.1 * frame
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    return FrameInfo(frame_idx=frame, timestamp=0.5 * frame, T_world_cam=T, K=K, width=640, height=480)


@dataclass(frozen=True)
class SeededMap:
    map_id: str
    mug: str
    table: str
    chair: str
    mug_dup: str
    lamp: str


def seed_map(
    driver: object, map_id: str, encoder: str = "test-encoder", vectors: dict[str, np.ndarray] | None = None
) -> SeededMap:
    """Three frames: a mug standing on a table, a chair and a duplicate mug, then a lamp and the merge.

    Frame 0 creates O0 (mug) and O1 (table) with O0 -STANDING_ON-> O1; frame 1 creates O2 (chair) and
    O3 (a second mug); frame 2 creates O4 (lamp) and merges O3 into O0. ``vectors`` (concept -> unit vector)
    replaces the orthonormal concept vectors.
    """
    from service.records import MapSpec
    from service.store.writer import MapStore

    store = MapStore(driver)
    store.apply_schema(E)
    store.ensure_map(
        MapSpec(map_id=map_id, encoder=encoder, semantic_dim=E, dense_dim=D, voxel_size=VOXEL, name="seeded")
    )
    v = vectors if vectors is not None else concept_vectors()
    ids = [f"{map_id}:O{i}" for i in range(5)]
    mug = _obj(ids[0], 0, (1.0, 0.0, 0.8), v["mug"], 3)
    table = _obj(ids[1], 0, (1.0, 0.0, 0.4), v["table"], 6)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(0),
            segments=(segment_of(map_id, 0, 0, mug), segment_of(map_id, 0, 1, table)),
            created=(mug.id, table.id),
            objects=(mug, table),
            predicates=(Predicate(mug.id, "STANDING_ON", table.id, 0.9),),
            descriptions=(about(mug, "mug"), about(table, "table")),
        ),
    )
    chair = _obj(ids[2], 1, (3.0, 1.0, 0.5), v["chair"], 4)
    dup = _obj(ids[3], 1, (1.05, 0.0, 0.8), _unit(v["mug"] + 0.3 * v["lamp"]), 2)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(1),
            segments=(segment_of(map_id, 1, 0, chair), segment_of(map_id, 1, 1, dup)),
            created=(chair.id, dup.id),
            objects=(chair, dup),
            descriptions=(about(chair, "chair"), about(dup, "mug")),
        ),
    )
    lamp = _obj(ids[4], 2, (-2.0, 2.0, 1.5), v["lamp"], 5)
    dup_retired = _obj(ids[3], 1, (1.05, 0.0, 0.8), dup.semantic, 2, retired=2)
    mug2 = _obj(ids[0], 2, (1.02, 0.0, 0.8), v["mug"], 3, first=0, n_obs=2)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(2),
            segments=(segment_of(map_id, 2, 0, lamp), segment_of(map_id, 2, 1, mug2)),
            created=(lamp.id,),
            objects=(lamp, dup_retired, mug2),
            merges=(Merge(absorbed=dup.id, into=mug.id),),
            descriptions=(about(lamp, "lamp"), about(mug2, "mug")),
        ),
    )
    return SeededMap(map_id=map_id, mug=ids[0], table=ids[1], chair=ids[2], mug_dup=ids[3], lamp=ids[4])


@pytest.fixture
def seeded(driver: object, map_id: str) -> Iterator[SeededMap]:
    """The seeded map, deleted after the test (it would otherwise stay in the shared database)."""
    from service.store.writer import MapStore

    yield seed_map(driver, map_id)
    MapStore(driver).delete_map(map_id)  # type: ignore[arg-type]


def make_settings(tmp_path: Path, **api: object) -> Settings:
    return Settings(
        home=tmp_path,
        api=ApiSettings(spool_dir=tmp_path / "spool", api_keys_file=tmp_path / "keys.json", **api),
    )


@pytest.fixture
def encoder() -> FakeTextEncoder:
    return FakeTextEncoder()


@pytest.fixture
def keys(tmp_path: Path) -> dict[str, str]:
    """One API key per role in the test's key file: role -> key."""
    from service.api.security import KeyStore, Role

    store = KeyStore(tmp_path / "keys.json")
    return {role.value: store.add(role, name=f"test-{role.value}")[0] for role in Role}


@pytest.fixture
def auth(keys: dict[str, str]) -> dict[str, dict[str, str]]:
    """role -> request headers carrying that role's key."""
    return {role: {"Authorization": f"Bearer {key}"} for role, key in keys.items()}


@pytest.fixture
def client(
    driver: object, tmp_path: Path, encoder: FakeTextEncoder, keys: dict[str, str]
) -> Iterator[object]:
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    app = create_app(make_settings(tmp_path), driver=driver, text_encoder_factory=lambda name: encoder)
    with TestClient(app) as c:
        yield c


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
