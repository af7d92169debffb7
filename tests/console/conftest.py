"""Fixtures of the console's tests: a small map with history, the API on a real port, headless Chromium.

Chromium is Debian's (``apt-get install chromium``, done by ``./ssg.sh setup``), driven by Playwright for Python
through ``executable_path`` (Playwright's own browser download cannot work on these machines). The API runs with
closed reads, so every page works with a read-role key, the one the page is given. Screenshots go to
``build/test-artifacts/console/`` (or ``$SSG_TEST_ARTIFACTS``).
"""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest

from service.records import FrameDelta, FrameInfo, MapSpec, Merge, ObjectState, Predicate, SegmentRecord
from tests.api.conftest import E, FakeTextEncoder, concept_vectors, make_settings, segment_of

VOXEL = 0.05
D = 16
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu-sandbox"]


def chromium_path() -> str:
    """Debian's Chromium (or ``$SSG_CHROMIUM``); a clear failure when it is not installed."""
    path = os.environ.get("SSG_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not path:
        pytest.fail(
            "Chromium is not installed: run ./ssg.sh setup (apt-get install chromium) or set SSG_CHROMIUM"
        )
    return path


def artifacts_dir(repo_root: Path) -> Path:
    d = Path(os.environ.get("SSG_TEST_ARTIFACTS") or repo_root / "build" / "test-artifacts" / "console")
    d.mkdir(parents=True, exist_ok=True)
    return d


# ---------------------------------------------------------------------- the map


def _block(corner: tuple[int, int, int], size: tuple[int, int, int]) -> np.ndarray:
    """Voxel cells of a solid box."""
    axes = [np.arange(c, c + s) for c, s in zip(corner, size, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.int32)


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / np.linalg.norm(v)).astype(np.float32)


def _state(oid: str, frame: int, cells: np.ndarray, emb: np.ndarray, **kw: Any) -> ObjectState:
    pts = (cells + 0.5) * VOXEL
    return ObjectState(
        id=oid,
        first_frame=kw.get("first", frame),
        last_frame=frame,
        n_obs=kw.get("n_obs", 1),
        weight=float(kw.get("n_obs", 1)),
        centroid=pts.mean(0).astype(np.float32),
        bbox_min=pts.min(0).astype(np.float32),
        bbox_max=pts.max(0).astype(np.float32),
        descriptor=np.zeros(11, dtype=np.float32),
        dense=_unit(np.ones(D)),
        semantic=emb,
        voxels=cells,
        retired_frame=kw.get("retired"),
    )


def _segment(map_id: str, frame: int, j: int, o: ObjectState) -> SegmentRecord:
    return segment_of(map_id, frame, j, o, n_points=len(o.voxels))


def _frame(k: int) -> FrameInfo:
    """A camera circling the scene at 1.5 m height, looking at the origin."""
    a = 0.4 * k - 1.0
    eye = np.array([3.2 * np.cos(a), 3.2 * np.sin(a), 1.5])
    fwd = -eye / np.linalg.norm(eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, fwd, eye
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    return FrameInfo(frame_idx=k, timestamp=0.5 * k, T_world_cam=T, K=K, width=640, height=480)


@dataclass(frozen=True)
class ConsoleMap:
    map_id: str
    table: str
    mug: str
    chair: str
    mug_dup: str
    lamp: str
    frames: int = 3


def seed_console_map(driver: Any, map_id: str) -> ConsoleMap:
    """Three frames: a table with a mug standing on it; then a chair and a second mug; then a lamp, the
    second mug merged into the first, and the chair close by the table. Objects are solid blocks of cells."""
    from service.store.writer import MapStore

    store = MapStore(driver)
    store.apply_schema(E)
    store.ensure_map(
        MapSpec(
            map_id=map_id,
            encoder="test-encoder",
            semantic_dim=E,
            dense_dim=D,
            voxel_size=VOXEL,
            name="console",
        )
    )
    v = concept_vectors()
    ids = [f"{map_id}:O{i}" for i in range(5)]
    table = _state(ids[0], 0, _block((-10, -6, 12), (20, 12, 3)), v["table"])
    mug = _state(ids[1], 0, _block((-2, -2, 15), (4, 4, 4)), v["mug"])
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_frame(0),
            segments=(_segment(map_id, 0, 0, table), _segment(map_id, 0, 1, mug)),
            created=(table.id, mug.id),
            objects=(table, mug),
            predicates=(Predicate(mug.id, "STANDING_ON", table.id, 0.9),),
        ),
    )
    chair = _state(ids[2], 1, _block((16, -4, 0), (8, 8, 18)), v["chair"])
    dup = _state(ids[3], 1, _block((2, -2, 15), (3, 3, 3)), _unit(v["mug"] + 0.3 * v["lamp"]))
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_frame(1),
            segments=(_segment(map_id, 1, 0, chair), _segment(map_id, 1, 1, dup)),
            created=(chair.id, dup.id),
            objects=(chair, dup),
        ),
    )
    lamp = _state(ids[4], 2, _block((-26, 10, 0), (3, 3, 30)), v["lamp"])
    dup_retired = _state(ids[3], 1, dup.voxels, dup.semantic, retired=2)
    mug2 = _state(ids[1], 2, np.concatenate([mug.voxels, dup.voxels]), v["mug"], first=0, n_obs=2)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_frame(2),
            segments=(_segment(map_id, 2, 0, lamp), _segment(map_id, 2, 1, mug2)),
            created=(lamp.id,),
            objects=(lamp, dup_retired, mug2),
            merges=(Merge(absorbed=dup.id, into=mug.id),),
            predicates=(Predicate(chair.id, "CLOSE_BY", table.id, 0.6),),
        ),
    )
    _keep_mug_view(store, map_id, mug.id)
    return ConsoleMap(map_id=map_id, table=ids[0], mug=ids[1], chair=ids[2], mug_dup=ids[3], lamp=ids[4])


def _keep_mug_view(store: Any, map_id: str, mug: str) -> None:
    """The mug's best view, as a worker keeps it: a red disc on grey, cropped from a 320x240 frame."""
    import cv2

    from service.pipeline.thumbnails import crop_jpeg
    from service.records import BestView

    rgb = np.full((240, 320, 3), 120, np.uint8)
    cv2.circle(rgb, (160, 120), 40, (220, 30, 30), -1)
    store.acquire_lease(map_id, "console-seed", ttl_s=30)
    try:
        view = BestView(mug, crop_jpeg(rgb, (120, 80, 200, 160)), 0.8, 2, f"{map_id}:F2:S1")
        store.keep_thumbnails(map_id, [view], lease_owner="console-seed")
    finally:
        store.release_lease(map_id, "console-seed")


@pytest.fixture(scope="session")
def console_map(driver: Any) -> ConsoleMap:
    return seed_console_map(driver, f"console-{uuid.uuid4().hex[:10]}")


# ---------------------------------------------------------------------- the API on a port


def ensure_bundle() -> None:
    """Build the console's script bundle and the docs' assets when missing or older than their sources (as
    ./ssg.sh setup does), so that a checkout tested without the set-up still tests the pages it holds."""
    import subprocess

    from service.api.console.routes import BUNDLE
    from service.api.docs import DOCS_ASSETS

    root = BUNDLE.parents[2]
    sources = [*root.joinpath("src").glob("*.js"), root / "package-lock.json", root / "build.mjs"]
    built = [BUNDLE, DOCS_ASSETS / "swagger-ui-bundle.js", DOCS_ASSETS / "redoc.standalone.js"]
    newest = max(p.stat().st_mtime for p in sources)
    if all(p.is_file() and p.stat().st_mtime >= newest for p in built):
        return
    npm = shutil.which("npm")
    if npm is None:
        pytest.fail("npm is not installed: run ./ssg.sh setup (it builds the console's bundle with npm)")
    installed = root / "node_modules" / ".package-lock.json"
    if not installed.is_file() or installed.stat().st_mtime < (root / "package-lock.json").stat().st_mtime:
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=root, check=True)
    subprocess.run([npm, "run", "--silent", "build"], cwd=root, check=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LiveServer:
    base: str
    read_key: str
    app: Any
    state_dir: Path


@pytest.fixture(scope="session")
def console_server(driver: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """The API with closed reads (every data call needs a key) on a free port, served by uvicorn."""
    import uvicorn

    from service.api.app import create_app
    from service.api.security import KeyStore, Role

    ensure_bundle()
    tmp = tmp_path_factory.mktemp("console-api")
    settings = make_settings(tmp, open_reads=False)
    read_key, _ = KeyStore(tmp / "keys.json").add(Role.read, name="console-test")
    encoder = FakeTextEncoder()
    app = create_app(settings, driver=driver, text_encoder_factory=lambda name: encoder)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            pytest.fail("the API did not start for the console tests")
        time.sleep(0.05)
    try:
        yield LiveServer(base=f"http://127.0.0.1:{port}", read_key=read_key, app=app, state_dir=tmp)
    finally:
        server.should_exit = True
        thread.join(timeout=10)


# ---------------------------------------------------------------------- the browser


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path(), headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@dataclass
class Watched:
    """A page and what it did: console errors, uncaught exceptions, every request it made."""

    page: Any
    base: str
    errors: list[str] = field(default_factory=list)
    requests: list[tuple[str, str]] = field(default_factory=list)
    """(method, url) of every request."""

    def foreign_requests(self) -> list[str]:
        own = urlsplit(self.base).netloc
        return [
            u
            for _, u in self.requests
            if urlsplit(u).scheme not in ("data", "blob") and urlsplit(u).netloc != own
        ]

    def open(self, path: str) -> None:
        self.page.goto(self.base + path)
        self.page.wait_for_selector("body[data-ready=true]", timeout=30_000)


@pytest.fixture
def console(browser: Any, console_server: LiveServer) -> Iterator[Watched]:
    """A fresh page holding the read-role key (as an operator who typed it), watched for errors and requests.

    At the end the test fails if the page logged a console error, threw, or asked another host for anything.
    """
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    context.add_init_script(f"sessionStorage.setItem('ssg-console-key', {console_server.read_key!r})")
    page = context.new_page()
    page.set_default_timeout(20_000)
    w = Watched(page=page, base=console_server.base)
    page.on("console", lambda m: m.type == "error" and w.errors.append(m.text))
    page.on("pageerror", lambda e: w.errors.append(f"uncaught: {e}"))
    page.on("request", lambda r: w.requests.append((r.method, r.url)))
    try:
        yield w
        assert w.errors == [], f"the page logged errors: {w.errors}"
        assert w.foreign_requests() == [], f"requests to another host: {w.foreign_requests()}"
    finally:
        context.close()
