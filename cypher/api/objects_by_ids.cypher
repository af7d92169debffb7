// Summaries of the given objects of one map (order is the caller's).
UNWIND $ids AS oid
MATCH (o:Object {id: oid})
WHERE o.map_id = $map_id
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.retired_frame AS retired_frame,
       o.retired_reason AS retired_reason,
       o.n_obs AS n_obs, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min,
       o.bbox_max AS bbox_max, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about
