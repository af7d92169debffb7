// Merges retire the absorbed object (never delete it) and retire its live predicates in the same frame.
UNWIND $rows AS row
MATCH (a:Object {id: row.absorbed})
MATCH (b:Object {id: row.into})
WHERE a.map_id = $map_id AND b.map_id = $map_id
MERGE (a)-[r:MERGED_INTO]->(b)
SET r.frame = $frame_idx, a.retired_frame = $frame_idx
WITH a
OPTIONAL MATCH (a)-[p]-(:Object)
WHERE type(p) IN $predicate_types AND p.retired_frame IS NULL
SET p.retired_frame = $frame_idx
RETURN count(DISTINCT a) AS written
