// Eviction's read-back: the live predicates with an end among these objects, both ends alive (a predicate
// between two of them comes twice; the caller keeps one).
UNWIND $ids AS id
MATCH (o:Object {id: id})-[r]-(x:Object)
WHERE type(r) IN $predicate_types AND r.retired_frame IS NULL
  AND o.retired_frame IS NULL AND x.retired_frame IS NULL
RETURN startNode(r).id AS subject, type(r) AS predicate, endNode(r).id AS object, r.score AS score,
       r.source AS source
