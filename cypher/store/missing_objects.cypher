// Which of the given object ids exist in the map (to name the unknown ones in an error).
UNWIND $ids AS id
MATCH (o:Object {id: id})
WHERE o.map_id = $map_id
RETURN o.id AS id
