// Rehydration: the stored working state of every alive object of a map: its id, its packed state (Object.state,
// service.store.codec.state_from_bytes), its cells, and for a node written before Object.state existed the
// columns that held its state then (legacy; null otherwise).
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL
RETURN o.id AS id, o.state AS state, o.voxels AS voxels,
       CASE WHEN o.state IS NULL THEN o {.first_frame, .last_frame, .n_obs, .weight, .bbox_min, .bbox_max,
         .descriptor, .dense, .embedding, .observed_runs,
         centroid: [o.centroid.x, o.centroid.y, o.centroid.z]} END AS legacy
