// The observations (segments) of one object, frame by frame, with their view quality.
MATCH (s:Segment)-[:ASSIGNED_TO]->(o:Object {id: $object_id})
MATCH (s)-[:OBSERVED_IN]->(f:Frame)
RETURN f.idx AS frame, f.t AS t_s, s.id AS segment, s.n_points AS n_points, s.view_score AS view_score
ORDER BY frame, segment
