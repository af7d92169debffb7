// Nearest objects of one map (alive now, or as of frame $as_of) by cosine through the vector index, with their summaries. The index spans every
// map, so the caller asks it for $fetch neighbours in proportion to the map's share of all objects
// (MapReader.nearest): about 4 * $top_k of them are expected to be this map's.
// The index's scores are approximate (quantised HNSW over embedding_indexed, a copy that may lag the exact
// embedding by a cosine of up to 0.01), so the best 4 * top_k candidates of this map are re-scored with the
// exact embedding and re-ranked: both paths report the same score for the same object. Objects whose copy is
// not yet written (label :IndexPending: new, or drifted, since the last store/index_embeddings) are not in the
// index or are there with a stale copy; they are few, and all of them are scored exactly too.
// Scores are (1 + cosine) / 2; the service reports the cosine.
CALL db.index.vector.queryNodes('object_embedding', $fetch, $vector) YIELD node, score
WITH node AS o, score
WHERE o.map_id = $map_id
  AND ($as_of IS NULL OR (o.first_frame <= $as_of AND (o.retired_frame IS NULL OR o.retired_frame > $as_of)))
  AND ($as_of IS NOT NULL OR o.retired_frame IS NULL)
WITH o, score
ORDER BY score DESC
LIMIT 4 * $top_k
WITH collect(o) AS indexed
CALL () {
  MATCH (p:IndexPending)
  WHERE p.map_id = $map_id AND p.embedding IS NOT NULL
    AND ($as_of IS NULL OR (p.first_frame <= $as_of AND (p.retired_frame IS NULL OR p.retired_frame > $as_of)))
    AND ($as_of IS NOT NULL OR p.retired_frame IS NULL)
  RETURN collect(p) AS pending
}
UNWIND indexed + pending AS o
WITH DISTINCT o
WITH o, vector.similarity.cosine(o.embedding, $vector) AS score
ORDER BY score DESC, o.id
LIMIT $top_k
RETURN o.id AS id, score, o.first_frame AS first_frame, o.last_frame AS last_frame,
       o.retired_frame AS retired_frame, o.n_obs AS n_obs, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid,
       o.bbox_min AS bbox_min, o.bbox_max AS bbox_max, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about
