// Delete the :Map node itself (after its layers); returns whether it existed.
OPTIONAL MATCH (m:Map {id: $map_id})
WITH m, m IS NOT NULL AS existed
DETACH DELETE m
RETURN existed
