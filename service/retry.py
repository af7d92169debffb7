"""Retrying store calls through Neo4j outages: exponential backoff, a total budget, a warning per retry.

The worker's (``service.worker``) and ``ssg map``'s connection use it; its warnings go to the worker's log.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

from service.errors import StoreUnavailable

T = TypeVar("T")
log = logging.getLogger("service.worker")


class _Counts(Protocol):
    retries: int


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff while the store is unavailable."""

    first_s: float = 0.5
    """First wait."""
    max_s: float = 8.0
    """Longest single wait."""
    give_up_s: float = 600.0
    """Total time without the store after which the worker stops (StoreUnavailable)."""


def _transient_errors() -> tuple[type[BaseException], ...]:
    from neo4j.exceptions import ServiceUnavailable, SessionExpired, TransientError

    return (ServiceUnavailable, SessionExpired, TransientError, StoreUnavailable, ConnectionError)


def with_retry(
    fn: Callable[[], T],
    what: str,
    policy: RetryPolicy,
    report: _Counts | None = None,
    sleep: Callable[[float], None] = time.sleep,
    on_retry: Callable[[BaseException, float], None] | None = None,
) -> T:
    """Call ``fn`` until it succeeds, waiting with exponential backoff on store-unavailable errors.

    Raises:
        StoreUnavailable: the store stayed unreachable for ``policy.give_up_s``.
    """
    errors = _transient_errors()
    wait = policy.first_s
    started = time.monotonic()
    while True:
        try:
            return fn()
        except errors as exc:
            if time.monotonic() - started > policy.give_up_s:
                raise StoreUnavailable(
                    f"{what}: Neo4j stayed unavailable for {policy.give_up_s:.0f} s ({exc}); "
                    f"the map is intact up to its last committed frame, run the same command again"
                ) from exc
            if report is not None:
                report.retries += 1
            log.warning(
                "%s: Neo4j unavailable (%s); retrying in %.1f s (giving up %.0f s after the first failure)",
                what,
                exc,
                wait,
                policy.give_up_s,
            )
            if on_retry is not None:
                on_retry(exc, wait)
            sleep(wait)
            wait = min(wait * 2, policy.max_s)
