// Nearest objects by cosine through the vector index (it spans all maps: over-fetch $fetch, then filter).
// The index score is (1 + cosine) / 2; the service reports the cosine.
CALL db.index.vector.queryNodes('object_embedding', $fetch, $vector) YIELD node, score
WITH node AS o, score
WHERE o.map_id = $map_id
  AND ($as_of IS NULL OR (o.first_frame <= $as_of AND (o.retired_frame IS NULL OR o.retired_frame > $as_of)))
  AND ($as_of IS NOT NULL OR o.retired_frame IS NULL)
RETURN o.id AS id, score
ORDER BY score DESC, id
LIMIT $top_k
