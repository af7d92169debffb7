// Record the applied schema version; applied_at only changes when the version does.
MERGE (v:SchemaVersion {id: $id})
ON CREATE SET v.applied_at = datetime()
WITH v, v.version AS previous
SET v.version = $version, v.embedding_dim = $dim
SET v.applied_at = CASE WHEN previous IS NULL OR previous <> $version THEN datetime() ELSE v.applied_at END
RETURN previous
