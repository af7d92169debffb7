// Schema 1 -> 2: drop the vector index of schema 1, which indexed the exact Object.embedding (rewritten every
// frame an object is seen); apply_schema then recreates it on Object.embedding_indexed.
DROP INDEX object_embedding IF EXISTS
