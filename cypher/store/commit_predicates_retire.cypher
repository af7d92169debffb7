// Predicates no longer predicted get retired_frame; a triple that is not live is ignored.
UNWIND $rows AS row
MATCH (a:Object {id: row.subject})-[r:$(row.predicate)]->(b:Object {id: row.object})
WHERE a.map_id = $map_id AND b.map_id = $map_id AND r.retired_frame IS NULL
SET r.retired_frame = $frame_idx
RETURN count(r) AS written
