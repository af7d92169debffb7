"""The worker's CPU priority: a batch process beside an interactive API (``ssg map --nice``, ``SSG_WORKER__NICE``).

``lower_priority(n)`` raises the calling process's niceness by ``n`` with ``os.nice``, so the kernel's fair
scheduler gives the worker's threads a smaller weight than the API's when both want the CPU (nice 10 weighs
about a tenth of nice 0) and the full CPU when the API is idle. It is called first thing in a worker process,
before any thread starts: on Linux the niceness is a thread's, and threads inherit their creator's.

What it does not do: it lowers only the worker process. Neo4j does the worker's commits at its own priority,
and processes in other control groups (other containers, other systemd units, other sessions under
autogroup scheduling) are weighed by their group's share, not by nice: there ``cpu_shares`` (compose) or
``CPUWeight`` (systemd) is the knob.
"""

from __future__ import annotations

import logging
import os

from service.errors import InvalidInput

log = logging.getLogger(__name__)

MAX_NICE = 19
"""The lowest priority Linux has; a niceness above it is clamped to it by the kernel."""


def check_nice(nice: object, what: str = "worker nice") -> int:
    """``nice`` as an increment ``os.nice`` can apply without privileges; ``what`` names it in the error
    (``--nice``, ``SSG_WORKER__NICE``). A string of digits (the environment) is read as its integer.

    Raises:
        InvalidInput: not an integer in 0..19 (a negative one would raise the priority, which needs root).
    """
    value = nice.strip() if isinstance(nice, str) else nice
    if isinstance(value, str) and value.isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_NICE:
        raise InvalidInput(
            f"{what} must be an integer in 0..{MAX_NICE} (0: the priority it was started with, {MAX_NICE}: the "
            f"lowest), got {nice!r}; a negative value would raise the worker's priority, which needs root"
        )
    return value


def lower_priority(nice: int) -> int:
    """Raise this process's niceness by ``nice`` (0: nothing); returns the niceness it now has.

    Raises:
        InvalidInput: ``nice`` outside 0..19.
    """
    nice = check_nice(nice)
    if nice == 0:
        return os.nice(0)
    now = os.nice(nice)
    log.info("worker CPU priority lowered: niceness now %d (+%d)", now, nice)
    return now
