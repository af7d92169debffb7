// Benchmark baseline only (ssg bench store): the map's frame pointer.
MATCH (m:Map {id: $map_id})
SET m.last_frame = $frame_idx
