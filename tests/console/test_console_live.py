"""A console page opened while a real ``ssg map`` run writes the map shows the new frames without a reload.

The worker is the real command (offline preset) draining a spool that the test fills with the committed
sample's frames: two before the page opens, two more after, so the page must pick them up live.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from tests.console.conftest import Watched, artifacts_dir

pytestmark = pytest.mark.neo4j


def _wait_for_frame(store: Any, map_id: str, idx: int, proc: subprocess.Popen[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(
                f"ssg map exited with {proc.returncode}: {proc.stderr.read()[-3000:] if proc.stderr else ''}"
            )
        try:
            last = store.last_frame(map_id)
        except Exception:  # the map does not exist until the worker creates it
            last = None
        if last is not None and last >= idx:
            return
        time.sleep(0.1)
    pytest.fail(f"ssg map did not commit frame {idx} of {map_id} within {timeout_s:.0f} s")


def test_a_page_open_during_a_live_ssg_map_run_shows_new_frames_without_reload(
    console: Watched, driver: Any, neo4j_server: tuple[str, Any], tmp_path: Path, repo_root: Path
) -> None:
    from service.sources import open_source
    from service.spool import Spool
    from service.store.writer import MapStore

    map_id = f"live-{uuid.uuid4().hex[:10]}"
    spool = Spool(tmp_path / "spool")
    frames = list(open_source(f"sim:{repo_root / 'tests/data/sample'}", end=4))
    for f in frames[:2]:
        spool.put(map_id, f)
    env = {
        **os.environ,
        "NEO4J_URI": neo4j_server[0],
        "SSG_API__SPOOL_DIR": str(tmp_path / "spool"),
        "SSG_HOME": str(tmp_path / "state"),
        "PYTHONPATH": str(repo_root),
        "OMP_NUM_THREADS": "1",
    }
    cmd = [sys.executable, "-m", "service.cli", "map", "--source", f"spool:{map_id}", "--map-id", map_id]
    cmd += ["--preset", "offline", "--follow", "--no-progress", "--lease-ttl", "5"]
    proc = subprocess.Popen(
        cmd, env=env, cwd=repo_root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    store = MapStore(driver)
    try:
        _wait_for_frame(store, map_id, 1, proc, timeout_s=240)
        console.open(f"/console?map={map_id}")
        page = console.page
        assert page.get_by_test_id("frame-label").inner_text().startswith("frame 1 of 1 (now)")
        # A locator assertion, not wait_for_function: the console's CSP has no 'unsafe-eval', and Chromium 156
        # refuses the function Playwright would build from a string there.
        expect(page.locator("#live-owner")).not_to_have_text("none", timeout=60_000)
        assert str(proc.pid) in page.locator("#live-owner").inner_text()  # the worker's lease

        for f in frames[2:]:
            spool.put(map_id, f)
        page.wait_for_selector("body[data-frame='3']", timeout=120_000)
        assert page.get_by_test_id("frame-label").inner_text().startswith("frame 3 of 3 (now)")
        assert page.locator("#live-frame").inner_text() == "3"
        assert float(page.locator("#live-fps").inner_text()) > 0
        assert page.get_by_test_id("timeline").get_attribute("max") == "3"
        page.screenshot(path=str(artifacts_dir(repo_root) / "live-ssg-map.png"))
        # The worker kept a best-view crop of its objects, each a JPEG of at most 16 KB.
        with driver.session() as s:
            n, kept, largest = (
                s.run(
                    "MATCH (o:Object {map_id: $m}) RETURN count(o), count(o.thumbnail), max(size(o.thumbnail))",
                    m=map_id,
                )
                .single()
                .values()
            )
        assert kept == n > 0 and 0 < largest <= 16 * 1024
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
