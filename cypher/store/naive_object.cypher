// Benchmark baseline only (ssg bench store): one object in its own auto-commit query.
MERGE (o:Object {id: $id})
SET o.map_id = $map_id, o.first_frame = $first_frame, o.last_frame = $last_frame, o.n_obs = $n_obs,
    o.weight = $weight, o.centroid = point({x: $cx, y: $cy, z: $cz}), o.bbox_min = $bbox_min,
    o.bbox_max = $bbox_max, o.embedding = $embedding, o.embedding_indexed = $embedding, o.dense = $dense, o.voxels = $voxels
