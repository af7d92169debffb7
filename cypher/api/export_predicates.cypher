// Predicates between objects of a map live now ($as_of null) or after frame $as_of, for export. As of a frame:
// both objects alive then and the relationship made by then and not retired by then (its score is today's).
MATCH (a:Object {map_id: $map_id})-[r]->(b:Object)
WHERE b.map_id = $map_id AND NOT type(r) IN ['MERGED_INTO']
  AND CASE WHEN $as_of IS NULL
        THEN a.retired_frame IS NULL AND b.retired_frame IS NULL AND r.retired_frame IS NULL
        ELSE r.first_frame <= $as_of AND (r.retired_frame IS NULL OR r.retired_frame > $as_of)
             AND a.first_frame <= $as_of AND (a.retired_frame IS NULL OR a.retired_frame > $as_of)
             AND b.first_frame <= $as_of AND (b.retired_frame IS NULL OR b.retired_frame > $as_of)
      END
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score, r.source AS source,
       r.first_frame AS first_frame, r.last_frame AS last_frame
ORDER BY subject, predicate, object
