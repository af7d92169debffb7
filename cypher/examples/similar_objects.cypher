// Objects most similar in appearance to a given object (vision-language embedding, vector index).
MATCH (q:Object {id: $object_id})
CALL db.index.vector.queryNodes('object_embedding', 50, q.embedding) YIELD node, score
WITH q, node, score
WHERE node.map_id = q.map_id AND node.id <> q.id AND node.retired_frame IS NULL
RETURN node.id AS id, 2 * score - 1 AS cosine
ORDER BY cosine DESC
LIMIT 5
