// Predicates first predicted or retired in one frame.
MATCH (a:Object {map_id: $map_id})-[r]->(b:Object)
WHERE type(r) IN $predicate_types AND (r.first_frame = $frame_idx OR r.retired_frame = $frame_idx)
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score, r.source AS source,
       r.first_frame = $frame_idx AS added, r.retired_frame = $frame_idx AS retired
