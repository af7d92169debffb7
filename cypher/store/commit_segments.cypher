// The frame's observations, each linked to its frame and to the object it was assigned to.
MATCH (f:Frame {uid: $frame_uid})
UNWIND $rows AS row
MATCH (o:Object {id: row.object_id})
WHERE o.map_id = $map_id
MERGE (s:Segment {id: row.id})
SET s += row.props, s.centroid = point({x: row.cx, y: row.cy, z: row.cz})
MERGE (s)-[:OBSERVED_IN]->(f)
MERGE (s)-[:ASSIGNED_TO]->(o)
RETURN count(s) AS written
