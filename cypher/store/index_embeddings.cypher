CYPHER replan=skip
// The vector index's copies for the objects that commits queued (label :IndexPending, set by
// store/commit_layers when an object is new or its exact embedding drifted from the copy): up to $limit of one
// map's objects get embedding_indexed = embedding, their current exact embedding, and leave the queue. One
// transaction for the batch: the index pays its per-transaction cost once, not in every frame's commit.
MATCH (o:IndexPending)
WHERE o.map_id = $map_id
WITH o
LIMIT $limit
SET o.embedding_indexed = o.embedding
REMOVE o:IndexPending
RETURN count(o) AS indexed
