// Embeddings of the objects alive now (or as of frame $as_of) of one map, for labelling against prompts.
MATCH (o:Object {map_id: $map_id})
WHERE o.embedding IS NOT NULL
  AND ($as_of IS NULL OR (o.first_frame <= $as_of AND (o.retired_frame IS NULL OR o.retired_frame > $as_of)))
  AND ($as_of IS NOT NULL OR o.retired_frame IS NULL)
RETURN o.id AS id, o.embedding AS embedding
ORDER BY id
