// Rehydration with eviction: the stored working state of the alive objects of a map seen at or after $since
// (the others stay out of memory: load_idle_boxes), with the columns of load_state_objects.
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL AND o.last_frame >= $since
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.n_obs AS n_obs,
       o.weight AS weight, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min,
       o.bbox_max AS bbox_max, o.descriptor AS descriptor, o.dense AS dense, o.embedding AS embedding,
       o.voxels AS voxels, o.observed_runs AS observed_runs
