// The stored spec of one map.
MATCH (m:Map {id: $map_id})
RETURN m.id AS map_id, m.name AS name, m.encoder AS encoder, m.semantic_dim AS semantic_dim,
       m.dense_dim AS dense_dim, m.voxel_size AS voxel_size, m.last_frame AS last_frame,
       m.next_object_seq AS next_object_seq
