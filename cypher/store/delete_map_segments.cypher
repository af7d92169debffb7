// Delete every :Segment of a map with its relationships, $batch per transaction (needs an auto-commit
// transaction); returns how many were deleted.
MATCH (n:Segment {map_id: $map_id})
CALL (n) { DETACH DELETE n } IN TRANSACTIONS OF $batch ROWS
RETURN count(*) AS deleted
