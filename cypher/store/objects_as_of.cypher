// The map as of frame $n: objects alive then, with the segments (frame_idx <= $n) assigned to them or to
// objects merged into them by frame $n; the caller aggregates the geometry from those segments.
MATCH (o:Object {map_id: $map_id})
WHERE o.first_frame <= $n AND (o.retired_frame IS NULL OR o.retired_frame > $n)
RETURN o.id AS id, o.first_frame AS first_frame,
       COLLECT {
         MATCH (src:Object)-[ms:MERGED_INTO*1..]->(o)
         WHERE all(r IN ms WHERE r.frame <= $n)
         RETURN src.id
       } AS absorbed,
       COLLECT {
         MATCH (src:Object)-[ms:MERGED_INTO*0..]->(o)
         WHERE all(r IN ms WHERE r.frame <= $n)
         MATCH (s:Segment)-[:ASSIGNED_TO]->(src)
         WHERE s.frame_idx <= $n
         RETURN [s.frame_idx, s.n_points, s.view_score, s.centroid.x, s.centroid.y, s.centroid.z,
                 s.bbox_min, s.bbox_max, s.semantic, s.voxels]
       } AS segments
