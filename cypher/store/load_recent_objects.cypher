// Rehydration with eviction: the stored working state of the alive objects of a map seen at or after $since
// (the others stay out of memory: load_idle_boxes), with the columns of load_state_objects.
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL AND o.last_frame >= $since
RETURN o.id AS id, o.state AS state, o.voxels AS voxels,
       CASE WHEN o.state IS NULL THEN o {.first_frame, .last_frame, .n_obs, .weight, .bbox_min, .bbox_max,
         .descriptor, .dense, .embedding, .observed_runs,
         centroid: [o.centroid.x, o.centroid.y, o.centroid.z]} END AS legacy
