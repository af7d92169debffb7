// Last statement of a frame commit: the map's frame pointer and object id sequence.
MATCH (m:Map {id: $map_id})
SET m.last_frame = $frame_idx,
    m.next_object_seq = CASE WHEN $next_object_seq > m.next_object_seq THEN $next_object_seq ELSE m.next_object_seq END,
    m.updated_at = datetime()
RETURN m.last_frame AS last_frame
