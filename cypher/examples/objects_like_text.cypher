// Objects ranked by similarity to a text given as embed (score (1 + cos) / 2).
// embed q: a red mug
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL
RETURN o.id AS id, o.label AS label, vector.similarity.cosine(o.embedding, $q) AS score
ORDER BY score DESC, id
LIMIT 5
