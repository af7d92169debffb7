// Every merge of a map: which object was absorbed into which, in which frame.
MATCH (a:Object {map_id: $map_id})-[m:MERGED_INTO]->(b:Object)
RETURN a.id AS absorbed, b.id AS into, m.frame AS frame
ORDER BY frame, absorbed
