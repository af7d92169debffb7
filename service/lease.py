"""The map's writer lease as the worker holds it: taken at start, renewed while the worker lives, given back
at the end.

The lease itself lives in the store (server-clock expiry, ``MapStore.acquire_lease``); this is the worker's side
of it: waiting for a dead writer's lease to expire (with a log line naming the holder), renewing it every third
of its ttl, and retrying through the store's transient errors like every other worker call. Renewal happens
before each commit and, from a heartbeat thread, while the worker waits: a worker following a spool or a live
source that sends no frame for a while still holds its map (the console shows it as the writer; another
writer waits instead of taking over). A killed worker's heartbeat dies with it, so its lease still lapses
after one ttl.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
import uuid
from typing import TYPE_CHECKING, Any

from service.errors import LeaseHeld
from service.retry import RetryPolicy, with_retry

if TYPE_CHECKING:
    from service.worker import WorkerReport

log = logging.getLogger("service.worker")
"""The worker's log: a lease wait is one of the worker's own lines."""


def default_owner() -> str:
    """A writer name unique to this process: host, pid and a random tag."""
    return f"worker@{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


class WriterLease:
    """The writer lease: taken at start (waiting for a dead writer's lease to expire), renewed as frames go."""

    def __init__(
        self,
        store: Any,
        map_id: str,
        owner: str,
        ttl_s: float,
        policy: RetryPolicy,
        report: WorkerReport | None,
    ):
        self.store, self.map_id, self.owner, self.ttl_s = store, map_id, owner, ttl_s
        self.policy, self.report = policy, report
        self.renewed_at = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._heartbeat: threading.Thread | None = None

    def acquire(self, wait_s: float) -> None:
        deadline = time.monotonic() + wait_s
        told = None
        while True:
            try:
                with_retry(
                    lambda: self.store.acquire_lease(self.map_id, self.owner, self.ttl_s),
                    "lease",
                    self.policy,
                    self.report,
                )
                self.renewed_at = time.monotonic()
                return
            except LeaseHeld as exc:
                # A writer killed with -9 leaves a live lease behind until its ttl passes.
                if time.monotonic() > deadline:
                    raise
                if exc.holder != told:
                    told = exc.holder
                    until = time.time() + (exc.expires_in_s or 0.0)
                    log.warning(
                        "map %s: waiting for the writer lease held by %s until %s (at most %.0f s more)",
                        self.map_id,
                        exc.holder,
                        time.strftime("%H:%M:%S UTC", time.gmtime(until)),
                        deadline - time.monotonic(),
                    )
                time.sleep(min(1.0, self.ttl_s / 4))

    def keep(self) -> None:
        """Renew the lease if a third of its ttl has passed since the last renewal (retaking it if it lapsed
        while the store was away and nobody else took it; ``LeaseHeld`` if somebody did)."""
        with self._lock:
            if time.monotonic() - self.renewed_at < self.ttl_s / 3:
                return
            self._renew()

    def _renew(self) -> None:
        try:
            with_retry(
                lambda: self.store.renew_lease(self.map_id, self.owner, self.ttl_s),
                "lease",
                self.policy,
                self.report,
            )
        except LeaseHeld:
            # Expired while the store was away; take it again if nobody else did.
            with_retry(
                lambda: self.store.acquire_lease(self.map_id, self.owner, self.ttl_s),
                "lease",
                self.policy,
                self.report,
            )
        self.renewed_at = time.monotonic()

    def start_heartbeat(self) -> None:
        """Renew the lease every third of its ttl from a daemon thread until ``release``."""
        if self._heartbeat is not None:
            return
        self._stop.clear()
        self._heartbeat = threading.Thread(target=self._beat, name=f"lease-{self.map_id}", daemon=True)
        self._heartbeat.start()

    def _beat(self) -> None:
        while not self._stop.wait(self.ttl_s / 6):
            try:
                self.keep()
            except Exception as exc:  # the commit path retakes or gives up on the lease and says so
                log.warning("map %s: lease heartbeat failed: %s", self.map_id, exc)

    def release(self) -> None:
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join(timeout=5.0)
            self._heartbeat = None
        with contextlib.suppress(Exception):
            self.store.release_lease(self.map_id, self.owner)
