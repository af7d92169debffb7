// Exact cosine scan over one map's objects: the fallback when the index's over-fetch kept too few.
MATCH (o:Object {map_id: $map_id})
WHERE o.embedding IS NOT NULL
  AND ($as_of IS NULL OR (o.first_frame <= $as_of AND (o.retired_frame IS NULL OR o.retired_frame > $as_of)))
  AND ($as_of IS NOT NULL OR o.retired_frame IS NULL)
WITH o, vector.similarity.cosine(o.embedding, $vector) AS score
RETURN o.id AS id, score
ORDER BY score DESC, id
LIMIT $top_k
