// Live predicates between alive objects of a map.
MATCH (a:Object {map_id: $map_id})-[r]->(b:Object)
WHERE a.retired_frame IS NULL AND b.retired_frame IS NULL AND r.retired_frame IS NULL
  AND b.map_id = $map_id AND NOT type(r) IN ['MERGED_INTO']
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score, r.source AS source,
       r.first_frame AS first_frame, r.last_frame AS last_frame
ORDER BY subject, predicate, object
