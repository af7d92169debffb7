// The observations of one frame and the object each was assigned to.
MATCH (s:Segment {map_id: $map_id, frame_idx: $frame_idx})-[:ASSIGNED_TO]->(o:Object)
RETURN s.id AS segment_id, s.frame_idx AS frame_idx, o.id AS object_id
