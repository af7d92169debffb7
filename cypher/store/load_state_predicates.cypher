// Rehydration: live predicates between alive objects of a map.
MATCH (a:Object {map_id: $map_id})-[r]->(b:Object)
WHERE type(r) IN $predicate_types AND r.retired_frame IS NULL
  AND a.retired_frame IS NULL AND b.retired_frame IS NULL
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score, r.source AS source
