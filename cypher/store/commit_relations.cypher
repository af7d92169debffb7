CYPHER replan=skip
// Third statement of a frame commit, in this order: the frame's delta_hash; merges (the absorbed object is retired, never deleted,
// and its live predicates are retired with it); predicates predicted again (the live relationship is
// refreshed); new predicates (a new relationship; a retired one stays as history); predicates no longer
// predicted (retired_frame; a triple that is not live is ignored); last, the map's frame pointer, id
// sequence and up axis (written only by a frame that set or changed it: $commit.up is null otherwise). Plans must not depend on the statistics (one that did scanned every object of the map, or every
// relationship of the database, per row): an object is found by its id alone, so the uniqueness index on
// Object.id is the only index that applies (MapStore checked that every id is "<map_id>:O<seq>" of this map,
// so no map_id filter is needed, and one would let the planner pick the map_id index instead), relationships
// only by a non-optional MATCH between found objects (an OPTIONAL MATCH or a pattern subquery may be answered
// with a scan of every relationship), and replan=skip keeps a plan once made, so no frame pays a replan.
// Every value is in the one map parameter $commit: the plan cache keys a plan by the types of the
// parameters (an empty list, a list of maps and null are different types: frames compiled new plans),
// and a map's entries do not count, so each statement is compiled once and never again per frame.
MATCH (m:Map {id: $commit.map_id})
// The frame's content hash is stored last: the client computes it while the first statements run.
MATCH (f:Frame {uid: $commit.frame_uid})
SET f.delta_hash = $commit.delta_hash
WITH m
CALL () {
  UNWIND $commit.merges AS row
  MATCH (a:Object {id: row.absorbed})
  MATCH (b:Object {id: row.into})
  MERGE (a)-[r:MERGED_INTO]->(b)
  SET r.frame = $commit.frame_idx, a.retired_frame = $commit.frame_idx
  RETURN count(a) AS merges_written
}
CALL () {
  UNWIND $commit.merges AS row
  MATCH (a:Object {id: row.absorbed})
  MATCH (a)-[p]-(:Object)
  WHERE type(p) IN $commit.predicate_types AND p.retired_frame IS NULL
  SET p.retired_frame = $commit.frame_idx
}
CALL () {
  UNWIND $commit.predicates AS row
  MATCH (a:Object {id: row.subject})
  MATCH (b:Object {id: row.object})
  MATCH (a)-[r]->(b)
  WHERE type(r) = row.predicate AND r.retired_frame IS NULL
  SET r.score = row.score, r.source = row.source, r.last_frame = $commit.frame_idx
  RETURN count(r) AS predicates_updated, collect(row.k) AS refreshed
}
CALL (refreshed) {
  UNWIND $commit.predicates AS row
  WITH row WHERE NOT row.k IN refreshed
  MATCH (a:Object {id: row.subject})
  MATCH (b:Object {id: row.object})
  CREATE (a)-[r:$(row.predicate) {first_frame: $commit.frame_idx}]->(b)
  SET r.score = row.score, r.source = row.source, r.last_frame = $commit.frame_idx
  RETURN count(r) AS predicates_created
}
CALL () {
  UNWIND $commit.predicates_removed AS row
  MATCH (a:Object {id: row.subject})
  MATCH (b:Object {id: row.object})
  MATCH (a)-[r]->(b)
  WHERE type(r) = row.predicate AND r.retired_frame IS NULL
  SET r.retired_frame = $commit.frame_idx
  RETURN count(r) AS predicates_retired
}
SET m.last_frame = $commit.frame_idx,
    m.next_object_seq = CASE WHEN $commit.next_object_seq > m.next_object_seq THEN $commit.next_object_seq ELSE m.next_object_seq END,
    m.updated_at = datetime(),
    m.up = coalesce($commit.up, m.up),
    m.up_source = coalesce($commit.up_source, m.up_source),
    m.up_frame = coalesce($commit.up_frame, m.up_frame)
RETURN merges_written, predicates_updated, predicates_created, predicates_retired
