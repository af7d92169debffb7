// Schema 1 -> 2: give every object written before schema 2 its indexed embedding copy (auto-commit, batched).
MATCH (o:Object)
WHERE o.embedding IS NOT NULL AND o.embedding_indexed IS NULL
CALL (o) {
  SET o.embedding_indexed = o.embedding
} IN TRANSACTIONS OF 2000 ROWS
