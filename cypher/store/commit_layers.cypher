// Second statement of a frame commit: the frame node (chained after the previous committed frame, or hung
// under the map when first), the full new state of every object the frame wrote, then the frame's segments,
// each linked to its frame and to the object it was assigned to. One statement: one round trip for the bulk.
MATCH (m:Map {id: $map_id})
MERGE (f:Frame {uid: $frame_uid})
SET f += $frame, f.committed_at = datetime()
WITH m, f
CALL (m, f) {
  OPTIONAL MATCH (p:Frame {uid: $prev_uid})
  FOREACH (_ IN CASE WHEN p IS NULL THEN [1] ELSE [] END | MERGE (m)-[:FIRST_FRAME]->(f))
  FOREACH (_ IN CASE WHEN p IS NULL THEN [] ELSE [1] END | MERGE (p)-[:NEXT]->(f))
}
CALL () {
  UNWIND $objects AS row
  MERGE (o:Object {id: row.id})
  SET o += row.props, o.centroid = point({x: row.cx, y: row.cy, z: row.cz})
  RETURN count(o) AS objects_written
}
CALL (f) {
  UNWIND $segments AS row
  MATCH (o:Object {id: row.object_id})
  WHERE o.map_id = $map_id
  MERGE (s:Segment {id: row.id})
  SET s += row.props, s.centroid = point({x: row.cx, y: row.cy, z: row.cz})
  MERGE (s)-[:OBSERVED_IN]->(f)
  MERGE (s)-[:ASSIGNED_TO]->(o)
  RETURN count(s) AS segments_written
}
RETURN objects_written, segments_written
