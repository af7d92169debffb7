// Objects of the same map most similar in appearance to a given object (exact cosine of their embeddings).
MATCH (q:Object {id: $object_id})
MATCH (o:Object {map_id: q.map_id})
WHERE o.id <> q.id AND o.retired_frame IS NULL
RETURN o.id AS id, 2 * vector.similarity.cosine(q.embedding, o.embedding) - 1 AS cosine
ORDER BY cosine DESC, id
LIMIT 5
