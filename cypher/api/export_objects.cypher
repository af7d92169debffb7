// Every alive object of a map with its voxels (bytes: little-endian int32 triples), for export.
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.n_obs AS n_obs,
       [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min, o.bbox_max AS bbox_max,
       o.descriptor AS descriptor, o.voxels AS voxels, o.embedding AS embedding
ORDER BY id
