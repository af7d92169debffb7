// Index of the last committed frame of a map (null before the first commit); no row: no such map.
MATCH (m:Map {id: $map_id})
RETURN m.last_frame AS last_frame
