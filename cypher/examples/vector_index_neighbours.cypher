// Nearest neighbours of an object through the vector index 'object_embedding'. The index spans all maps:
// ask for many neighbours and keep those of the object's map. Index scores are (1 + cosine) / 2.
MATCH (q:Object {id: $object_id})
CALL db.index.vector.queryNodes('object_embedding', 200, q.embedding) YIELD node, score
WITH q, node, score
WHERE node.map_id = q.map_id AND node.id <> q.id AND node.retired_frame IS NULL
RETURN node.id AS id, 2 * score - 1 AS cosine
ORDER BY cosine DESC
LIMIT 5
