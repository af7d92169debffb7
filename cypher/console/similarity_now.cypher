// Every alive object's cosine similarity to $vector, for the console's heat map (Neo4j's score is
// (1 + cosine) / 2; the caller maps it back to [-1, 1]).
MATCH (o:Object {map_id: $map_id})
WHERE o.retired_frame IS NULL AND o.embedding IS NOT NULL
RETURN o.id AS id, vector.similarity.cosine(o.embedding, $vector) AS score
