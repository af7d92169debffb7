// Ids of a map's objects that have a best-view thumbnail (the console shows them beside the map as of a frame).
MATCH (o:Object {map_id: $map_id})
WHERE o.thumbnail IS NOT NULL
RETURN o.id AS id
