// Benchmark baseline only (ssg bench store): one object in its own auto-commit query. Like commit_layers it
// queues the object for the vector index (:IndexPending) instead of writing embedding_indexed, so that both
// paths write the same graph and the comparison counts only how they write it.
MERGE (o:Object {id: $id})
SET o.map_id = $map_id, o.first_frame = $first_frame, o.last_frame = $last_frame, o.n_obs = $n_obs,
    o.weight = $weight, o.centroid = point({x: $cx, y: $cy, z: $cz}), o.bbox_min = $bbox_min,
    o.bbox_max = $bbox_max, o.embedding = $embedding, o.dense = $dense, o.voxels = $voxels,
    o:IndexPending
