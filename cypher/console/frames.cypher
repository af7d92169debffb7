// The operator console's timeline: a map's committed frames after index $since (-1: all) in index order, with
// their time, camera pose (16 floats, row-major camera-to-world) and commit time (epoch ms, server clock).
MATCH (f:Frame {map_id: $map_id})
WHERE f.idx > $since
RETURN f.idx AS frame_idx, f.t AS t, f.pose AS pose, f.committed_at.epochMillis AS committed_ms,
       f.n_segments AS n_segments
ORDER BY frame_idx
