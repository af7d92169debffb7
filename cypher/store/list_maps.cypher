// Every map with its last committed frame, its up axis and its number of alive objects.
MATCH (m:Map)
RETURN m.id AS map_id, m.name AS name, m.encoder AS encoder, m.semantic_dim AS semantic_dim,
       m.voxel_size AS voxel_size, m.last_frame AS last_frame, m.up AS up, m.up_source AS up_source,
       m.up_frame AS up_frame,
       COUNT { MATCH (o:Object {map_id: m.id}) WHERE o.retired_frame IS NULL } AS n_objects
ORDER BY map_id
