// Objects of a map, alive now unless $include_retired, in id order (O2 before O10: by the number after ':O'), one page.
MATCH (o:Object {map_id: $map_id})
WHERE $include_retired OR o.retired_frame IS NULL
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.retired_frame AS retired_frame,
       o.retired_reason AS retired_reason,
       o.n_obs AS n_obs, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min,
       o.bbox_max AS bbox_max, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about
ORDER BY toInteger(substring(id, size($map_id) + 2))
SKIP $skip LIMIT $limit
