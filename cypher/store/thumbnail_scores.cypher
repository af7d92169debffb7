// The view quality of every kept best-view crop of a map (a resumed worker replaces them only by better views).
MATCH (o:Object {map_id: $map_id})
WHERE o.thumbnail_score IS NOT NULL
RETURN o.id AS id, o.thumbnail_score AS score
