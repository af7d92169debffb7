// The operator console's timeline: every committed frame of a map in index order, with its time, camera pose
// (16 floats, row-major camera-to-world) and commit time (epoch ms, the server's clock).
MATCH (f:Frame {map_id: $map_id})
RETURN f.idx AS idx, f.t AS t, f.pose AS pose, f.committed_at.epochMillis AS committed_ms,
       f.n_segments AS n_segments
ORDER BY idx
