// The committed frames of a map with their time and camera position (a point, metres).
MATCH (f:Frame {map_id: $map_id})
RETURN f.idx AS frame, f.t AS t_s, [f.position.x, f.position.y, f.position.z] AS camera_position
ORDER BY frame
LIMIT 100
