// Look up one object by id: its box and frames.
MATCH (o:Object {id: $object_id})
RETURN o.id AS id, o.bbox_min AS bbox_min, o.bbox_max AS bbox_max, o.first_frame AS first_frame,
       o.last_frame AS last_frame, o.retired_frame AS retired_frame
