// How many objects a listing of the map now matches, before paging: alive (or all with $include_retired),
// optionally inside a box on the centroid ($lo, $hi) or within $radius of $center (null: no such filter).
MATCH (o:Object {map_id: $map_id})
WHERE ($include_retired OR o.retired_frame IS NULL)
  AND ($lo IS NULL OR point.withinBBox(o.centroid, point({x: $lo[0], y: $lo[1], z: $lo[2]}),
                                       point({x: $hi[0], y: $hi[1], z: $hi[2]})))
  AND ($center IS NULL
       OR point.distance(o.centroid, point({x: $center[0], y: $center[1], z: $center[2]})) <= $radius)
RETURN count(o) AS n
