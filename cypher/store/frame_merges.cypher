// Merges of one frame: the absorbed objects are among the objects the frame wrote.
MATCH (f:Frame {uid: $frame_uid})
UNWIND f.updated AS absorbed_id
MATCH (a:Object {id: absorbed_id})-[r:MERGED_INTO]->(b:Object)
WHERE r.frame = f.idx
RETURN a.id AS absorbed, b.id AS into
ORDER BY absorbed
