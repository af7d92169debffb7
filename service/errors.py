"""One exception hierarchy for the whole domain; the API maps each class to an HTTP status in one place."""

from __future__ import annotations


class SSGError(Exception):
    """Base of every error the service raises on purpose. The message says what was wrong and what was expected."""


class InvalidInput(SSGError):
    """A value given by a user (a file, a request body, a CLI option) is malformed."""


class PoisonFrame(InvalidInput):
    """A frame that fails deterministically in the worker (perception, association, or a malformed delta).

    Retrying it gives the same error, so a source with a dead-letter folder (the spool) moves it there and the map
    goes on; any other source stops with the cause.
    """

    def __init__(self, frame_idx: int, cause: BaseException) -> None:
        self.frame_idx = frame_idx
        self.reason = f"{type(cause).__name__}: {cause}"
        super().__init__(f"frame {frame_idx} cannot be mapped: {self.reason}")


class NotFound(SSGError):
    """A map, frame or object that was asked for does not exist."""


class Conflict(SSGError):
    """The request contradicts what is stored (a frame out of order, a different delta for a committed frame)."""


class LeaseHeld(Conflict):
    """Another writer holds the live lease of this map."""

    def __init__(self, message: str, holder: str | None = None, expires_in_s: float | None = None) -> None:
        super().__init__(message)
        self.holder = holder
        """The writer that holds the lease, when known."""
        self.expires_in_s = expires_in_s
        """Seconds until that lease expires unless renewed, when known."""


class StoreUnavailable(SSGError):
    """The graph database cannot be reached (after the retries the caller allowed)."""


class QueryRefused(SSGError):
    """A Cypher query was refused before it ran (not read-only, forbidden clause or procedure)."""


class AnswerTooLarge(QueryRefused):
    """A read query's answer passed the byte bound; fetching stopped and nothing was returned."""


class QueryTimeout(SSGError):
    """A read query ran past its time limit and was stopped."""


class ModelUnavailable(SSGError):
    """A model's weights are not configured or cannot be loaded offline."""


class Overloaded(SSGError):
    """A bounded resource (the ingest spool) is full; retry later."""

    def __init__(self, message: str, retry_after_s: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s
