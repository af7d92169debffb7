// Objects of a map (alive or not): decides between an exact scan and the vector index for text queries.
MATCH (o:Object {map_id: $map_id})
RETURN count(o) AS n
