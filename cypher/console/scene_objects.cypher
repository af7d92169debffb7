// The operator console's 3D view of the map now: alive objects with their stored geometry (voxels as bytes,
// decoded by the caller) and whether the worker kept a best-view thumbnail, without the embeddings.
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.n_obs AS n_obs,
       [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min, o.bbox_max AS bbox_max,
       o.voxels AS voxels, o.thumbnail IS NOT NULL AS has_thumbnail
