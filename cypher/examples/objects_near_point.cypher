// Objects whose centroid is within 1.5 m of a point, nearest first (uses the point index on centroid).
MATCH (o:Object)
WHERE point.distance(o.centroid, point({x: $x, y: $y, z: $z})) <= 1.5
  AND o.map_id = $map_id AND o.retired_frame IS NULL
RETURN o.id AS id, point.distance(o.centroid, point({x: $x, y: $y, z: $z})) AS distance_m
ORDER BY distance_m
LIMIT 10
