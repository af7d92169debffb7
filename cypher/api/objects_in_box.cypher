// Objects of a map whose centroid lies inside an axis-aligned box (point index on centroid).
MATCH (o:Object)
WHERE point.withinBBox(o.centroid, point({x: $lo[0], y: $lo[1], z: $lo[2]}), point({x: $hi[0], y: $hi[1], z: $hi[2]}))
  AND o.map_id = $map_id AND ($include_retired OR o.retired_frame IS NULL)
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.retired_frame AS retired_frame,
       o.retired_reason AS retired_reason,
       o.n_obs AS n_obs, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min,
       o.bbox_max AS bbox_max, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about
ORDER BY toInteger(substring(id, size($map_id) + 2))
SKIP $skip LIMIT $limit
