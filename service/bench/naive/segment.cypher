// Benchmark baseline only (ssg bench store): one segment and its two relationships in its own query.
MATCH (f:Frame {uid: $frame_uid})
MATCH (o:Object {id: $object_id})
MERGE (s:Segment {id: $id})
SET s.map_id = $map_id, s.frame_idx = $frame_idx, s.centroid = point({x: $cx, y: $cy, z: $cz}),
    s.n_points = $n_points, s.view_score = $view_score, s.dense = $dense, s.semantic = $semantic,
    s.voxels = $voxels
MERGE (s)-[:OBSERVED_IN]->(f)
MERGE (s)-[:ASSIGNED_TO]->(o)
