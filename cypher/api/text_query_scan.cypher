// Exact cosine scan over one map's objects (alive now, or as of frame $as_of), with their summaries: small
// maps, and the fallback when the index's candidates kept too few of this map's objects.
MATCH (o:Object {map_id: $map_id})
WHERE o.embedding IS NOT NULL
  AND ($as_of IS NULL OR (o.first_frame <= $as_of AND (o.retired_frame IS NULL OR o.retired_frame > $as_of)))
  AND ($as_of IS NOT NULL OR o.retired_frame IS NULL)
WITH o, vector.similarity.cosine(o.embedding, $vector) AS score
ORDER BY score DESC, o.id
LIMIT $top_k
RETURN o.id AS id, score, o.first_frame AS first_frame, o.last_frame AS last_frame,
       o.retired_frame AS retired_frame, o.n_obs AS n_obs, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid,
       o.bbox_min AS bbox_min, o.bbox_max AS bbox_max, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about
