// List the objects alive now in a map, with their centroid (metres) and how often they were observed.
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL
RETURN o.id AS id, [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.n_obs AS n_obs
ORDER BY o.n_obs DESC, id
LIMIT 20
