"""Cluster-ready access: through a ``neo4j://`` routing URI the API's reads run in READ transactions (a
cluster's readers), commits in write transactions (its leader), and every session of a runtime starts from
the bookmarks of the process's last commit, so it reads what it wrote. Tested against the single local
instance, which answers routing requests with itself in every role."""

from __future__ import annotations

from collections.abc import Collection, Iterator

import numpy as np
import pytest
from neo4j import GraphDatabase, Neo4jDriver
from neo4j.api import BookmarkManager
from neo4j.exceptions import ClientError

from service.config import Settings
from service.ids import object_id
from service.records import FrameDelta, FrameInfo, MapSpec, ObjectState
from service.runtime import Runtime


class RecordingBookmarks(BookmarkManager):
    """The driver's bookmark manager, recording what each session asked for before its transaction."""

    def __init__(self) -> None:
        self.inner = GraphDatabase.bookmark_manager()
        self.handed_out: list[frozenset[str]] = []

    def update_bookmarks(self, previous: Collection[str], new: Collection[str]) -> None:
        self.inner.update_bookmarks(previous, new)

    def get_bookmarks(self) -> Collection[str]:
        found = self.inner.get_bookmarks()
        self.handed_out.append(frozenset(found))
        return found


@pytest.fixture
def routed(neo4j_server: tuple[str, tuple[str, str] | None]) -> Iterator[Runtime]:
    uri, _ = neo4j_server
    scheme, sep, rest = uri.partition("://")
    routing = "neo4j" + ("+s" if scheme.endswith("+s") else "") + sep + rest
    base = Settings()
    settings = base.model_copy(update={"neo4j": base.neo4j.model_copy(update={"uri": routing})})
    with Runtime.open(settings, start_local=False) as rt:
        yield rt


def _one_object_frame(map_id: str, frame: int) -> FrameDelta:
    c = np.array([0.5, 0.0, float(frame)], np.float32)
    obj = ObjectState(
        id=object_id(map_id, frame),
        first_frame=frame,
        last_frame=frame,
        n_obs=1,
        weight=1.0,
        centroid=c,
        bbox_min=c - 0.1,
        bbox_max=c + 0.1,
        descriptor=np.zeros(11, np.float32),
        dense=np.full(8, 8**-0.5, np.float32),
        semantic=np.full(384, 384**-0.5, np.float32),
        voxels=np.array([[10, 0, frame]], np.int32),
    )
    info = FrameInfo(
        frame_idx=frame, timestamp=float(frame), T_world_cam=np.eye(4), K=np.eye(3), width=640, height=480
    )
    return FrameDelta(frame=info, segments=(), created=(obj.id,), objects=(obj,))


def test_a_routing_uri_sends_reads_to_read_transactions_and_reads_follow_the_process_writes(
    routed: Runtime, map_id: str
) -> None:
    assert isinstance(routed.driver, Neo4jDriver)  # the routing driver: reads and writes go by role
    recording = RecordingBookmarks()
    routed.bookmarks = recording
    store = routed.store()
    store._bookmarks = recording  # the store was made before the swap only in this test
    store.apply_schema(384)
    store.ensure_map(MapSpec(map_id=map_id, encoder="e", semantic_dim=384, dense_dim=8, voxel_size=0.05))
    for frame in range(3):
        store.commit_frame(map_id, _one_object_frame(map_id, frame))
        after_commit = frozenset(recording.inner.get_bookmarks())
        assert after_commit  # the commit left its bookmark with the process
        recording.handed_out.clear()
        with routed.reader() as reader:
            info = reader.map_info(map_id)  # a READ transaction, first of its session
        assert info.last_frame == frame and info.n_objects == frame + 1  # it reads what the process wrote
        assert recording.handed_out and recording.handed_out[0] >= after_commit  # ... from those bookmarks on
    assert store.last_frame(map_id) == 2  # the writer's own reads


def test_the_readers_session_refuses_writes(routed: Runtime, map_id: str) -> None:
    with routed.read_session() as session, pytest.raises(ClientError, match=r"(?i)read"):
        session.execute_read(lambda tx: tx.run("CREATE (:Object {id: $id})", id=map_id).consume())
    with routed.read_session() as session:
        found = session.execute_read(
            lambda tx: tx.run("MATCH (o:Object {id: $id}) RETURN count(o) AS n", id=map_id).single()
        )
    assert found is not None and found["n"] == 0


def test_reads_do_not_feed_the_process_bookmarks_with_other_writers_commits(routed: Runtime) -> None:
    # A read transaction's bookmark is the database's latest commit, here another writer's: kept, the next
    # request's BEGIN would wait for the commits in flight before it. Only the process's own writes are kept.
    with routed.driver.session(database=routed.database) as other:
        other.execute_write(lambda tx: tx.run("CREATE (n:RoutingScratch) DELETE n").consume())
        assert other.last_bookmarks()
    with routed.reader() as reader:
        reader.list_maps()  # a READ transaction
    with routed.read_session() as session:
        session.execute_read(lambda tx: tx.run("RETURN 1").consume())
    assert not routed.bookmarks.get_bookmarks()


def test_the_workers_reads_follow_its_writes_and_do_not_feed_its_bookmarks(
    routed: Runtime, map_id: str
) -> None:
    # The worker's store: a write keeps its bookmark, a read (the eviction's read-back) adds none, even when the
    # database's latest commit is another writer's, and still sees the write before it.
    from service.mapping.config import MappingConfig
    from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
    from service.worker import Worker, WorkerOptions

    store = routed.store()
    pipe, options = SyntheticPipeline(seed=2), WorkerOptions(pipeline_depth=0)
    Worker(store, map_id, pipe, MappingConfig(), options).run(synthetic_frames(2))
    own = set(routed.bookmarks.get_bookmarks())
    assert own
    with routed.driver.session(database=routed.database) as other:  # a commit that changes something
        other.execute_write(lambda tx: tx.run("CREATE (:RoutingScratch {map: $m})", m=map_id).consume())
        assert set(other.last_bookmarks().raw_values) != own
    state = store.load_state(map_id)
    objects, _ = store.load_objects(map_id, [o.id for o in state.objects])
    assert state.last_frame == 1 and len(objects) == len(state.objects) > 0
    assert set(routed.bookmarks.get_bookmarks()) == own
    store.delete_map(map_id)
    with routed.driver.session(database=routed.database) as other:
        other.execute_write(
            lambda tx: tx.run("MATCH (n:RoutingScratch {map: $m}) DELETE n", m=map_id).consume()
        )
