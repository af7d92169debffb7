"""Ingest -> spool -> worker -> query against a real Neo4j, and a text query with the real sentence encoder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline
from service.spool import SpoolSource
from service.store.writer import MapStore
from service.worker import RetryPolicy, Worker, WorkerOptions
from tests.api.conftest import FakeTextEncoder, make_settings


def _post_frame(c: TestClient, map_id: str, k: int, headers: dict[str, str]) -> int:
    rgb = np.full((24, 32, 3), 10 * k, dtype=np.uint8)
    depth = np.full((24, 32), 1500, dtype=np.uint16)
    T = np.eye(4)
    T[0, 3] = 0.05 * k
    r = c.post(
        f"/maps/{map_id}/frames",
        files={
            "rgb": ("c.png", cv2.imencode(".png", rgb)[1].tobytes()),
            "depth": ("d.png", cv2.imencode(".png", depth)[1].tobytes()),
        },
        data={
            "pose": json.dumps(T.tolist()),
            "intrinsics": json.dumps([[30, 0, 16], [0, 30, 12], [0, 0, 1]]),
            "depth_scale": "1000",
            "timestamp": str(0.1 * k),
        },
        headers=headers,
    )
    assert r.status_code == 202, r.text
    return r.json()["frame_idx"]


def test_ingest_worker_query(driver, reader, tmp_path: Path, map_id: str, auth) -> None:
    settings = make_settings(tmp_path)
    pipeline = SyntheticPipeline(seed=3, n_objects=12, per_frame=5)
    encoder = FakeTextEncoder(name=SyntheticPipeline.encoder_name)
    app = create_app(settings, driver=driver, text_encoder_factory=lambda name: encoder)
    with TestClient(app) as c:
        assert [_post_frame(c, map_id, k, auth["write"]) for k in range(4)] == [0, 1, 2, 3]
        assert 'ssg_worker_lag_frames{map_id="' + map_id + '"} 4.0' in c.get("/metrics").text

        store = MapStore(driver)
        source = SpoolSource(settings.api.spool_dir, map_id)
        options = WorkerOptions(retry=RetryPolicy(first_s=0.05, max_s=0.5, give_up_s=30.0))
        report = Worker(store, map_id, pipeline, MappingConfig(), options).run(source)
        assert report.frames_committed == 4
        assert len(SpoolSource(settings.api.spool_dir, map_id)) == 0  # acknowledged after commit

        text = c.get("/metrics").text
        assert f'ssg_frames_committed{{map_id="{map_id}"}} 4.0' in text
        assert f'ssg_worker_lag_frames{{map_id="{map_id}"}} 0.0' in text
        objects = c.get(f"/maps/{map_id}/objects").json()["objects"]
        alive = {s.id for s in reader.objects_as_of(map_id)}
        assert {o["id"] for o in objects} == alive and alive
        changes = c.get(f"/maps/{map_id}/frames/3/changes").json()
        assert changes["frame_idx"] == 3 and changes["segments"]
        rows = c.post(
            "/cypher",
            json={
                "query": "MATCH (f:Frame {map_id: $m}) RETURN f.idx ORDER BY f.idx",
                "params": {"m": map_id},
            },
        ).json()["rows"]
        assert rows == [[0], [1], [2], [3]]
        # The next ingested frame continues after the committed ones.
        assert _post_frame(c, map_id, 9, auth["write"]) == 4
        # A text query ranks the object whose embedding is nearest to the query's.
        snaps = reader.objects_as_of(map_id)
        q = encoder.encode_text(["mug"])[0]
        best = max(snaps, key=lambda s: float(s.embedding @ q) / float(np.linalg.norm(s.embedding)))
        hits = c.post(f"/maps/{map_id}/query/text", json={"text": "mug", "top_k": 3}).json()["hits"]
        assert hits[0]["object"]["id"] == best.id


@pytest.mark.slow
def test_text_query_with_the_real_sentence_encoder(driver, tmp_path: Path, map_id: str) -> None:
    from service.pipeline.encoders import CONSE_NAME, text_encoder_for
    from tests.api.conftest import seed_map

    encoder = text_encoder_for(CONSE_NAME)
    phrases = {
        "mug": "a ceramic coffee mug",
        "table": "a wooden dining table",
        "chair": "an office chair",
        "lamp": "a desk lamp",
    }
    vectors = dict(zip(phrases, encoder.encode_text(list(phrases.values())), strict=True))
    seeded = seed_map(driver, map_id, encoder=CONSE_NAME, vectors=vectors)
    app = create_app(make_settings(tmp_path), driver=driver)  # default factory: text_encoder_for
    try:
        with TestClient(app) as c:
            for text, expected in (
                ("cup of coffee", seeded.mug),
                ("somewhere to sit", seeded.chair),
                ("a light", seeded.lamp),
            ):
                r = c.post(f"/maps/{map_id}/query/text", json={"text": text, "top_k": 2})
                assert r.status_code == 200, r.text
                assert r.json()["hits"][0]["object"]["id"] == expected, (text, r.json()["hits"])
    finally:
        # Left in the shared database, the map would have every later API start load the sentence model.
        MapStore(driver).delete_map(map_id)
