// Live spatial relations between objects of a map (subject -[PREDICATE]-> object), most confident first.
MATCH (a:Object {map_id: $map_id})-[r:STANDING_ON|LYING_ON|SUPPORTED_BY|ATTACHED_TO|INSIDE|CLOSE_BY|TOUCHING]->(b:Object)
WHERE r.retired_frame IS NULL AND a.retired_frame IS NULL AND b.retired_frame IS NULL
RETURN a.id AS subject, type(r) AS predicate, b.id AS object, r.score AS score
ORDER BY score DESC
LIMIT 50
