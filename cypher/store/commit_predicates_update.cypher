// Predicates predicted again: refresh the live relationship of that type.
UNWIND $rows AS row
MATCH (a:Object {id: row.subject})-[r:$(row.predicate)]->(b:Object {id: row.object})
WHERE a.map_id = $map_id AND b.map_id = $map_id AND r.retired_frame IS NULL
SET r.score = row.score, r.source = row.source, r.last_frame = $frame_idx
RETURN count(r) AS written
