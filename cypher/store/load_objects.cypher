// Eviction's read-back (service.mapping.eviction): the stored working state of these alive objects of a map,
// by id (the uniqueness index on Object.id), with the columns of load_state_objects.
UNWIND $ids AS id
MATCH (o:Object {id: id})
WHERE o.map_id = $map_id AND o.retired_frame IS NULL
RETURN o.id AS id, o.first_frame AS first_frame, o.last_frame AS last_frame, o.n_obs AS n_obs,
       o.weight AS weight, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min,
       o.bbox_max AS bbox_max, o.descriptor AS descriptor, o.dense AS dense, o.embedding AS embedding,
       o.voxels AS voxels, o.observed_runs AS observed_runs
