// Create a map on first use; an existing map keeps its stored spec (the caller compares it).
MERGE (m:Map {id: $map_id})
ON CREATE SET m.name = $name, m.encoder = $encoder, m.semantic_dim = $semantic_dim, m.dense_dim = $dense_dim,
              m.voxel_size = $voxel_size, m.schema_version = $schema_version, m.created_at = datetime(),
              m.next_object_seq = 0
RETURN m.id AS map_id, m.name AS name, m.encoder AS encoder, m.semantic_dim AS semantic_dim,
       m.dense_dim AS dense_dim, m.voxel_size AS voxel_size
