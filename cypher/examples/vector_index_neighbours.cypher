// Nearest neighbours of an object through the vector index 'object_embedding'. The index spans all maps:
// ask for many neighbours and keep those of the object's map. Objects whose indexed copy is not written yet
// (label :IndexPending, at most about a second of commits) are scored as well, and every candidate is scored
// with its exact embedding: vector.similarity.cosine gives (1 + cosine) / 2, like the index.
MATCH (q:Object {id: $object_id})
CALL db.index.vector.queryNodes('object_embedding', 200, q.embedding) YIELD node
WITH q, collect(node) AS found
CALL (q) {
  MATCH (p:IndexPending)
  WHERE p.map_id = q.map_id
  RETURN collect(p) AS pending
}
UNWIND found + pending AS node
WITH DISTINCT q, node
WHERE node.map_id = q.map_id AND node.id <> q.id AND node.retired_frame IS NULL
RETURN node.id AS id, 2 * vector.similarity.cosine(node.embedding, q.embedding) - 1 AS cosine
ORDER BY cosine DESC
LIMIT 5
