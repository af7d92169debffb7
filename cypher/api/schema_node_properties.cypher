// Property types per node label, sampled from a few nodes of each label (db.schema.nodeTypeProperties reads
// every node, too slow for GET /schema on a large database).
CALL db.labels() YIELD label
CALL (label) {
  MATCH (n:$(label))
  WITH n LIMIT $sample
  UNWIND keys(n) AS key
  RETURN key, collect(DISTINCT valueType(n[key])) AS types
}
RETURN [label] AS labels, key AS property, types
ORDER BY label, property
