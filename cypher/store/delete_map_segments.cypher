// Delete every :Segment of a map with its relationships, in batches (needs an auto-commit transaction).
MATCH (n:Segment {map_id: $map_id})
CALL (n) { DETACH DELETE n } IN TRANSACTIONS OF 2000 ROWS
