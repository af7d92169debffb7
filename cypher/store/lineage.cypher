// An object's history: its observations (and those of objects merged into it), merges in and out.
MATCH (o:Object {id: $object_id})
OPTIONAL MATCH (o)-[out:MERGED_INTO]->(t:Object)
RETURN o.map_id AS map_id, o.first_frame AS first_frame, o.retired_frame AS retired_frame,
       o.retired_reason AS retired_reason,
       t.id AS merged_into, out.frame AS merged_frame,
       COLLECT {
         MATCH (src:Object)-[:MERGED_INTO*0..]->(o)
         MATCH (s:Segment)-[:ASSIGNED_TO]->(src)
         RETURN [s.frame_idx, s.id, src.id]
       } AS observations,
       COLLECT {
         MATCH (a:Object)-[r:MERGED_INTO]->(b:Object)-[:MERGED_INTO*0..]->(o)
         RETURN [a.id, b.id, r.frame]
       } AS absorbed
