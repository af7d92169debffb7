// One object: its state, live and retired predicates both ways, merges and observations.
MATCH (o:Object {id: $object_id})
OPTIONAL MATCH (m:Map {id: o.map_id})
RETURN o.id AS id, o.map_id AS map_id, o.first_frame AS first_frame, o.last_frame AS last_frame,
       o.retired_frame AS retired_frame, o.retired_reason AS retired_reason, o.n_obs AS n_obs, o.weight AS weight,
       [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min, o.bbox_max AS bbox_max,
       o.descriptor AS descriptor, o.n_voxels AS n_voxels,
       o {.label, .label_score, .labels, .label_scores, .vocabulary, .kind, .size, .bottom, .top} AS about, size(o.embedding) AS embedding_dim,
       coalesce(m.dense_dim, size(o.dense) / 4) AS dense_dim, m.encoder AS encoder, m.voxel_size AS voxel_size,
       COLLECT {
         MATCH (o)-[r]->(b:Object)
         WHERE NOT type(r) IN ['MERGED_INTO']
         RETURN {predicate: type(r), direction: 'out', other: b.id, score: r.score, source: r.source,
                 first_frame: r.first_frame, last_frame: r.last_frame, retired_frame: r.retired_frame}
       } + COLLECT {
         MATCH (o)<-[r]-(a:Object)
         WHERE NOT type(r) IN ['MERGED_INTO']
         RETURN {predicate: type(r), direction: 'in', other: a.id, score: r.score, source: r.source,
                 first_frame: r.first_frame, last_frame: r.last_frame, retired_frame: r.retired_frame}
       } AS relations,
       COLLECT { MATCH (o)-[x:MERGED_INTO]->(t:Object) RETURN {object_id: t.id, frame: x.frame} } AS merged_into,
       COLLECT { MATCH (src:Object)-[x:MERGED_INTO]->(o) RETURN {object_id: src.id, frame: x.frame} } AS merged_from,
       COLLECT {
         MATCH (s:Segment)-[:ASSIGNED_TO]->(o)
         RETURN {segment_id: s.id, frame_idx: s.frame_idx, n_points: s.n_points, view_score: s.view_score,
                 centroid: [s.centroid.x, s.centroid.y, s.centroid.z]}
         ORDER BY s.frame_idx, s.id
       } AS observations
