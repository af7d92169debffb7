// Benchmark baseline only (ssg bench store): one merge in its own auto-commit query.
MATCH (a:Object {id: $absorbed})
MATCH (b:Object {id: $into})
MERGE (a)-[r:MERGED_INTO]->(b)
SET r.frame = $frame_idx, a.retired_frame = $frame_idx
