// One object's best-view crop (JPEG bytes; null when the worker kept none), and whether the object exists.
OPTIONAL MATCH (o:Object {id: $object_id})
RETURN o IS NOT NULL AS found, o.thumbnail AS jpeg
