// The stored spec of one map, its progress and its up axis (absent before a frame set it).
MATCH (m:Map {id: $map_id})
RETURN m.id AS map_id, m.name AS name, m.encoder AS encoder, m.semantic_dim AS semantic_dim,
       m.dense_dim AS dense_dim, m.voxel_size AS voxel_size, m.last_frame AS last_frame,
       m.next_object_seq AS next_object_seq, m.up AS up, m.up_source AS up_source, m.up_frame AS up_frame
