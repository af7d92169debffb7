// Merges of one frame: the absorbed objects are among the objects the frame created or updated (an object
// created and absorbed in the same frame is only in `created`).
MATCH (f:Frame {uid: $frame_uid})
UNWIND coalesce(f.created, []) + coalesce(f.updated, []) AS absorbed_id
MATCH (a:Object {id: absorbed_id})-[r:MERGED_INTO]->(b:Object)
WHERE r.frame = f.idx
RETURN a.id AS absorbed, b.id AS into
ORDER BY absorbed
