// Rehydration with eviction: the id and box of each alive object of a map last seen before $since (what the
// mapper keeps of an evicted object).
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL AND o.last_frame < $since
RETURN o.id AS id, o.bbox_min AS bbox_min, o.bbox_max AS bbox_max
