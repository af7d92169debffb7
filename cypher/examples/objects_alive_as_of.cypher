// Objects alive as of frame $n: created by then and not merged away by then.
MATCH (o:Object {map_id: $map_id})
WHERE o.first_frame <= $n AND (o.retired_frame IS NULL OR o.retired_frame > $n)
RETURN o.id AS id, o.first_frame AS first_frame
ORDER BY first_frame, id
