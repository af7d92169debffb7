// Predicates without a live relationship of that type: a new relationship (a retired one stays as history).
UNWIND $rows AS row
MATCH (a:Object {id: row.subject})
MATCH (b:Object {id: row.object})
WHERE a.map_id = $map_id AND b.map_id = $map_id
  AND NOT EXISTS { MATCH (a)-[x:$(row.predicate)]->(b) WHERE x.retired_frame IS NULL }
MERGE (a)-[r:$(row.predicate) {first_frame: $frame_idx}]->(b)
SET r.score = row.score, r.source = row.source, r.last_frame = $frame_idx
RETURN count(r) AS written
