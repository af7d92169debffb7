// Objects of a map whose centroid is within $radius metres of a point (point index on centroid), nearest first.
MATCH (o:Object)
WHERE point.distance(o.centroid, point({x: $center[0], y: $center[1], z: $center[2]})) <= $radius
  AND o.map_id = $map_id AND ($include_retired OR o.retired_frame IS NULL)
WITH o, point.distance(o.centroid, point({x: $center[0], y: $center[1], z: $center[2]})) AS distance
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.retired_frame AS retired_frame,
       o.retired_reason AS retired_reason,
       o.n_obs AS n_obs, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min,
       o.bbox_max AS bbox_max, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about, distance
ORDER BY distance, toInteger(substring(id, size($map_id) + 2))
SKIP $skip LIMIT $limit
