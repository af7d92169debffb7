// Predicates between a map's objects that were live after frame $as_of (null: now), for the console's edges.
MATCH (a:Object {map_id: $map_id})-[r]->(b:Object)
WHERE type(r) IN $predicate_types AND b.map_id = $map_id
  AND CASE WHEN $as_of IS NULL THEN r.retired_frame IS NULL
           ELSE r.first_frame <= $as_of AND (r.retired_frame IS NULL OR r.retired_frame > $as_of) END
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score, r.source AS source,
       r.first_frame AS first_frame
ORDER BY subject, predicate, object
