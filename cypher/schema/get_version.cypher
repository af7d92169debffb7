// The schema version node (absent before the first apply_schema).
OPTIONAL MATCH (v:SchemaVersion {id: $id})
RETURN v.version AS version, v.embedding_dim AS embedding_dim
