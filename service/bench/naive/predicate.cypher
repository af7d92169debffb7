// Benchmark baseline only (ssg bench store): one predicate in its own auto-commit query.
MATCH (a:Object {id: $subject})
MATCH (b:Object {id: $object})
MERGE (a)-[r:$($predicate)]->(b)
ON CREATE SET r.first_frame = $frame_idx
SET r.score = $score, r.last_frame = $frame_idx
