// Store objects' best-view crops (JPEG bytes) when their view quality beats the kept one, for the writer that
// holds the map's live lease (server clock). One row per object: {object_id, jpeg, score, frame, segment_id}.
MATCH (m:Map {id: $map_id})
WHERE m.lease_owner = $owner AND m.lease_expires > timestamp()
UNWIND $rows AS row
MATCH (o:Object {id: row.object_id})
WHERE o.map_id = $map_id AND (o.thumbnail_score IS NULL OR row.score > o.thumbnail_score)
SET o.thumbnail = row.jpeg, o.thumbnail_score = row.score, o.thumbnail_frame = row.frame,
    o.thumbnail_segment = row.segment_id
RETURN count(o) AS written
