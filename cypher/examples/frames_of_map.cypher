// The committed frames of a map, with their time and camera position (translation of the pose).
MATCH (f:Frame {map_id: $map_id})
RETURN f.idx AS frame, f.t AS t_s, [f.pose[3], f.pose[7], f.pose[11]] AS camera_position, f.n_segments AS n_segments
ORDER BY frame
LIMIT 100
