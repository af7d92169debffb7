"""Fault test: the API process killed with -9 at random moments of a 20-frame ingest (25 kills; 8 frames and
2 kills in the default run), a client that retries with an ``Idempotency-Key``, and the map the worker makes of
the spool is exactly the fault-free one."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.mapping.compare import state_diffs
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline
from service.records import Frame
from service.spool import Spool, SpoolSource
from service.worker import RetryPolicy, Worker, WorkerOptions, open_frames
from tests.api.conftest import _free_port  # type: ignore[attr-defined]
from tests.worker.test_worker import _renamed


def _frames(n: int) -> list[Frame]:
    """``n`` small valid frames, different from each other (the synthetic pipeline maps them by index)."""
    import numpy as np

    rng = np.random.default_rng(16)
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-1, 1, 3)
        out.append(
            Frame(
                frame_idx=i,
                timestamp=0.1 * i,
                rgb=rng.integers(0, 255, (12, 16, 3), dtype=np.uint8),
                depth=rng.uniform(0.5, 3.0, (12, 16)).astype(np.float32),
                K=K,
                T_world_cam=T,
            )
        )
    return out


def _parts(frame: Frame) -> dict[str, Any]:
    import io
    import json

    import cv2
    import numpy as np

    ok, png = cv2.imencode(".png", frame.rgb[:, :, ::-1])
    assert ok
    depth = io.BytesIO()
    np.save(depth, frame.depth)
    return {
        "files": {
            "rgb": ("rgb.png", png.tobytes(), "image/png"),
            "depth": ("d.npy", depth.getvalue(), "application/octet-stream"),
        },
        "data": {
            "pose": json.dumps(frame.T_world_cam.tolist()),
            "intrinsics": json.dumps(frame.K.tolist()),
            "timestamp": repr(frame.timestamp),
        },
    }


class _Api:
    """``ssg api`` in a child process, killed with -9 and started again on demand."""

    def __init__(self, tmp_path: Path, neo4j_uri: str) -> None:
        from service.api.security import KeyStore, Role

        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        keys = tmp_path / "keys.json"
        self.key = KeyStore(keys).add(Role.write, name="kill-test")[0]
        self.env = {
            **os.environ,
            "PYTHONPATH": str(Path(__file__).resolve().parents[2]),
            "NEO4J_URI": neo4j_uri,
            "SSG_HOME": str(tmp_path / "home"),
            "SSG_API__SPOOL_DIR": str(tmp_path / "spool"),
            "SSG_API__API_KEYS_FILE": str(keys),
        }
        self.proc: subprocess.Popen[bytes] | None = None
        self.kills = 0

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "api", "--port", str(self.port), "--log-level", "warning"],
            env=self.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.base + "/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.1)
        raise AssertionError("the API did not start")

    def kill(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        self.kills += 1

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def _ingest_with_kills(api: _Api, map_id: str, frames: list[Frame], kills: int, seed: int) -> list[int]:
    """Post every frame until it is accepted; ``kills`` posts (a frame's retries too) get a kill -9 at a random
    moment of it."""
    rng = random.Random(seed)
    doomed = Counter(rng.randrange(len(frames)) for _ in range(kills))
    headers = {"Authorization": f"Bearer {api.key}"}
    indices = []
    with httpx.Client(base_url=api.base, timeout=30) as c:
        for i, frame in enumerate(frames):
            first: int | None = None
            while True:
                killer = None
                if doomed[i]:
                    # Somewhere in the request: before the spool write, during it, or after the 202 (then the
                    # client posts the accepted frame again, as one that missed the answer would).
                    killer = threading.Timer(rng.uniform(0.0, 0.06), api.kill)
                    killer.start()
                    doomed[i] -= 1
                try:
                    r = c.post(
                        f"/maps/{map_id}/frames",
                        headers={**headers, "Idempotency-Key": f"f{i}"},
                        **_parts(frame),
                    )
                except httpx.TransportError:
                    r = None
                if killer is not None:
                    killer.join()
                    api.start()
                if r is not None and r.status_code == 202:
                    index = r.json()["frame_idx"]
                    assert first is None or (index, r.json()["duplicate"]) == (first, True)
                    first = index if first is None else first
                    if not doomed[i]:
                        break
            indices.append(first)
    return indices


def _map_of_spool(store: Any, spool_dir: Path, map_id: str) -> Any:
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05))
    Worker(store, map_id, SyntheticPipeline(seed=16), MappingConfig(), options).run(
        open_frames(f"spool:{map_id}", spool_dir=spool_dir)
    )
    return store.load_state(map_id)


def _check(driver: Any, neo4j_uri: str, tmp_path: Path, map_id: str, n_frames: int, kills: int) -> None:
    from service.store.writer import MapStore

    frames = _frames(n_frames)
    api = _Api(tmp_path, neo4j_uri)
    api.start()
    try:
        indices = _ingest_with_kills(api, map_id, frames, kills, seed=kills)
    finally:
        api.stop()
    assert api.kills == kills
    assert indices == list(range(n_frames))
    spooled = list(SpoolSource(tmp_path / "spool", map_id))
    assert [f.frame_idx for f in spooled] == list(range(n_frames))
    assert [f.timestamp for f in spooled] == [f.timestamp for f in frames]
    store = MapStore(driver)
    ref = map_id + "-ref"
    clean = tmp_path / "clean-spool"
    for f in frames:
        Spool(clean).put(ref, f)
    try:
        got = _map_of_spool(store, tmp_path / "spool", map_id)
        want = _map_of_spool(store, clean, ref)
        assert got.last_frame == want.last_frame == n_frames - 1
        assert state_diffs(_renamed(want, ref, map_id), got) == []
    finally:
        store.delete_map(map_id)
        store.delete_map(ref)


@pytest.mark.neo4j
def test_a_few_kills_of_the_api_during_ingest_give_the_fault_free_map(
    driver: Any, neo4j_server: Any, tmp_path: Path, map_id: str
) -> None:
    _check(driver, neo4j_server[0], tmp_path, map_id, n_frames=8, kills=2)


@pytest.mark.slow
@pytest.mark.neo4j
def test_25_kills_of_the_api_during_ingest_give_the_fault_free_map(
    driver: Any, neo4j_server: Any, tmp_path: Path, map_id: str
) -> None:
    _check(driver, neo4j_server[0], tmp_path, map_id, n_frames=20, kills=25)
