// The frames-layer node, chained after the previous committed frame (or hung under the map when first).
MATCH (m:Map {id: $map_id})
MERGE (f:Frame {uid: $frame_uid})
SET f += $props, f.committed_at = datetime()
WITH m, f
OPTIONAL MATCH (p:Frame {uid: $prev_uid})
FOREACH (_ IN CASE WHEN p IS NULL THEN [1] ELSE [] END | MERGE (m)-[:FIRST_FRAME]->(f))
FOREACH (_ IN CASE WHEN p IS NULL THEN [] ELSE [1] END | MERGE (p)-[:NEXT]->(f))
RETURN f.uid AS uid
