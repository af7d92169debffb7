// Rehydration with eviction: the live predicates between alive objects of a map with an end seen at or after
// $since (the others leave memory with their ends).
MATCH (a:Object {map_id: $map_id})-[r]->(b:Object)
WHERE type(r) IN $predicate_types AND r.retired_frame IS NULL
  AND a.retired_frame IS NULL AND b.retired_frame IS NULL
  AND (a.last_frame >= $since OR b.last_frame >= $since)
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score, r.source AS source
