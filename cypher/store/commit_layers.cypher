CYPHER replan=skip
// Second statement of a frame commit: the frame node (chained after the previous committed frame, or hung
// under the map when first), the full new state of every object the frame wrote, then the frame's segments,
// each linked to its frame and to the object it was assigned to. One statement: one round trip for the bulk.
// commit_begin found no frame with this uid, so the frame, its segments (ids "<frame uid>:S<j>") and their
// relationships are new: CREATE, not MERGE (the uniqueness constraints would refuse a duplicate anyway).
// Every lookup is by a key alone, so its uniqueness index is the only index that applies (MapStore checked
// that each segment's object id is "<map_id>:O<seq>" of this map; a map_id filter would let the planner pick
// the map_id index), and replan=skip keeps a plan once made: no frame pays a replan.
// Every value is in the one map parameter $commit: the plan cache keys a plan by the types of the
// parameters (an empty list, a list of maps and null are different types: frames compiled new plans),
// and a map's entries do not count, so each statement is compiled once and never again per frame.
MATCH (m:Map {id: $commit.map_id})
CREATE (f:Frame {uid: $commit.frame_uid})
SET f += $commit.frame, f.committed_at = datetime()
WITH m, f
CALL (m, f) {
  OPTIONAL MATCH (p:Frame {uid: $commit.prev_uid})
  FOREACH (_ IN CASE WHEN p IS NULL THEN [1] ELSE [] END | CREATE (m)-[:FIRST_FRAME]->(f))
  FOREACH (_ IN CASE WHEN p IS NULL THEN [] ELSE [1] END | CREATE (p)-[:NEXT]->(f))
}
CALL () {
  UNWIND $commit.objects AS row
  MERGE (o:Object {id: row.id})
  SET o += row.props, o.centroid = point({x: row.cx, y: row.cy, z: row.cz})
  // The object's state as of this frame, for "as of n" reads (store/object_states_as_of).
  CREATE (v:ObjectVersion {object_id: row.id, frame_idx: row.props.updated_frame})
  SET v += row.version
  // The vector-indexed copy of the exact embedding needs rewriting only when the object is new or the exact
  // embedding has drifted from it: cosine below EMBEDDING_REFRESH_COSINE, $commit.refresh_score = (1 + that) / 2.
  // The commit does not write it (an HNSW insert at commit time was the largest part of a commit): it queues
  // the object with the label :IndexPending, and store/index_embeddings writes the copies of a batch later.
  WITH o, row, o.embedding_indexed IS NULL
       OR NOT coalesce(vector.similarity.cosine(o.embedding_indexed, row.props.embedding) >= $commit.refresh_score, false)
       AS refresh
  FOREACH (_ IN CASE WHEN refresh THEN [1] ELSE [] END | SET o:IndexPending)
  RETURN count(o) AS objects_written, count(CASE WHEN refresh THEN 1 END) AS embeddings_queued
}
CALL (f) {
  UNWIND $commit.segments AS row
  MATCH (o:Object {id: row.object_id})
  CREATE (s:Segment {id: row.id})
  SET s += row.props, s.centroid = point({x: row.cx, y: row.cy, z: row.cz})
  CREATE (s)-[:OBSERVED_IN]->(f)
  CREATE (s)-[:ASSIGNED_TO]->(o)
  RETURN count(s) AS segments_written
}
RETURN objects_written, embeddings_queued, segments_written
