"""The single-writer lease: conflicts, renewal, take-over after expiry, and fencing of commits."""

from __future__ import annotations

import time

import pytest

from service.bench.synthetic_map import SyntheticMap
from service.errors import InvalidInput, LeaseHeld, NotFound


def test_second_writer_is_refused_while_the_lease_is_live(store, spec) -> None:
    lease = store.acquire_lease(spec.map_id, "worker-a", ttl_s=30)
    assert (lease.owner, lease.taken_over_from) == ("worker-a", None)
    with pytest.raises(LeaseHeld, match="held by 'worker-a'"):
        store.acquire_lease(spec.map_id, "worker-b", ttl_s=30)
    again = store.acquire_lease(spec.map_id, "worker-a", ttl_s=60)  # re-acquiring one's own lease renews it
    assert again.expires_at_ms > lease.expires_at_ms
    renewed = store.renew_lease(spec.map_id, "worker-a", ttl_s=120)
    assert renewed.expires_at_ms > again.expires_at_ms
    with pytest.raises(LeaseHeld, match="held by 'worker-a'"):
        store.renew_lease(spec.map_id, "worker-b")


def test_expired_lease_is_taken_over_and_the_old_writer_is_fenced(store, spec) -> None:
    gen = SyntheticMap(spec, seed=1, segments_per_frame=4, new_per_frame=2, voxels_per_object=20)
    store.acquire_lease(spec.map_id, "worker-a", ttl_s=30)
    assert store.commit_frame(spec.map_id, gen.next_delta(), lease_owner="worker-a").applied
    # Shortened only after the commit, so that a slow commit on a loaded machine cannot outlive it; the expiry is
    # the server's clock at the renewal plus 0.1 s, so any delay before the next commit only makes it more expired.
    store.renew_lease(spec.map_id, "worker-a", ttl_s=0.1)
    time.sleep(0.3)
    with pytest.raises(LeaseHeld, match="no live lease"):
        store.commit_frame(spec.map_id, gen.next_delta(), lease_owner="worker-a")
    gen.next_frame -= 1  # that delta was refused; the next one reuses its index
    taken = store.acquire_lease(spec.map_id, "worker-b", ttl_s=30)
    assert taken.taken_over_from == "worker-a"
    with pytest.raises(LeaseHeld, match="held by 'worker-b'"):
        store.renew_lease(spec.map_id, "worker-a")
    with pytest.raises(
        LeaseHeld, match="'worker-a' may not commit frame 1: the live lease is held by 'worker-b'"
    ):
        store.commit_frame(spec.map_id, gen.next_delta(), lease_owner="worker-a")
    assert store.last_frame(spec.map_id) == 0
    assert store.release_lease(spec.map_id, "worker-a") is False
    assert store.release_lease(spec.map_id, "worker-b") is True
    fresh = store.acquire_lease(spec.map_id, "worker-c", ttl_s=30)
    assert fresh.taken_over_from is None


def test_lease_input_errors(store, spec) -> None:
    with pytest.raises(InvalidInput, match="positive"):
        store.acquire_lease(spec.map_id, "w", ttl_s=0)
    with pytest.raises(InvalidInput, match="non-empty"):
        store.acquire_lease(spec.map_id, "", ttl_s=1)
    with pytest.raises(NotFound):
        store.acquire_lease(spec.map_id + "-nope", "w")


def test_a_waiting_worker_keeps_its_lease_by_heartbeat_and_gives_it_back(store, spec) -> None:
    """A worker following a spool commits nothing for a while: its heartbeat holds the map (another writer is
    refused after several ttls), and release stops the heartbeat and frees the map at once."""
    from service.lease import WriterLease
    from service.retry import RetryPolicy

    lease = WriterLease(store, spec.map_id, "worker-a", ttl_s=3.0, policy=RetryPolicy(), report=None)
    lease.acquire(wait_s=5.0)
    lease.start_heartbeat()
    try:
        time.sleep(7.0)  # more than two ttls without a commit
        with pytest.raises(LeaseHeld, match="held by 'worker-a'"):
            store.acquire_lease(spec.map_id, "worker-b", ttl_s=30)
    finally:
        lease.release()
    assert lease._heartbeat is None
    assert store.acquire_lease(spec.map_id, "worker-b", ttl_s=30).taken_over_from is None
