// Third statement of a frame commit, in this order: merges (the absorbed object is retired, never deleted,
// and its live predicates are retired with it); predicates predicted again (refresh the live relationship);
// new predicates (a new relationship; a retired one stays as history); predicates no longer predicted
// (retired_frame; a triple that is not live is ignored); last, the map's frame pointer and id sequence.
MATCH (m:Map {id: $map_id})
CALL () {
  UNWIND $merges AS row
  MATCH (a:Object {id: row.absorbed})
  MATCH (b:Object {id: row.into})
  WHERE a.map_id = $map_id AND b.map_id = $map_id
  MERGE (a)-[r:MERGED_INTO]->(b)
  SET r.frame = $frame_idx, a.retired_frame = $frame_idx
  WITH a
  CALL (a) {
    OPTIONAL MATCH (a)-[p]-(:Object)
    WHERE type(p) IN $predicate_types AND p.retired_frame IS NULL
    SET p.retired_frame = $frame_idx
  }
  RETURN count(a) AS merges_written
}
CALL () {
  UNWIND $predicates AS row
  MATCH (a:Object {id: row.subject})-[r:$(row.predicate)]->(b:Object {id: row.object})
  WHERE a.map_id = $map_id AND b.map_id = $map_id AND r.retired_frame IS NULL
  SET r.score = row.score, r.source = row.source, r.last_frame = $frame_idx
  RETURN count(r) AS predicates_updated
}
CALL () {
  UNWIND $predicates AS row
  MATCH (a:Object {id: row.subject})
  MATCH (b:Object {id: row.object})
  WHERE a.map_id = $map_id AND b.map_id = $map_id
    AND NOT EXISTS { MATCH (a)-[x:$(row.predicate)]->(b) WHERE x.retired_frame IS NULL }
  MERGE (a)-[r:$(row.predicate) {first_frame: $frame_idx}]->(b)
  SET r.score = row.score, r.source = row.source, r.last_frame = $frame_idx
  RETURN count(r) AS predicates_created
}
CALL () {
  UNWIND $predicates_removed AS row
  MATCH (a:Object {id: row.subject})-[r:$(row.predicate)]->(b:Object {id: row.object})
  WHERE a.map_id = $map_id AND b.map_id = $map_id AND r.retired_frame IS NULL
  SET r.retired_frame = $frame_idx
  RETURN count(r) AS predicates_retired
}
SET m.last_frame = $frame_idx,
    m.next_object_seq = CASE WHEN $next_object_seq > m.next_object_seq THEN $next_object_seq ELSE m.next_object_seq END,
    m.updated_at = datetime()
RETURN merges_written, predicates_updated, predicates_created, predicates_retired
