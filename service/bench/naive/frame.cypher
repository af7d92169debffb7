// Benchmark baseline only (ssg bench store): one frame node in its own auto-commit query.
MATCH (m:Map {id: $map_id})
MERGE (f:Frame {uid: $uid})
SET f.map_id = $map_id, f.idx = $idx, f.t = $t
WITH f
OPTIONAL MATCH (p:Frame {uid: $prev_uid})
FOREACH (_ IN CASE WHEN p IS NULL THEN [] ELSE [1] END | MERGE (p)-[:NEXT]->(f))
