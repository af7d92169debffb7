// Delete every :Frame of a map with its relationships, $batch per transaction (needs an auto-commit
// transaction); returns how many were deleted.
MATCH (n:Frame {map_id: $map_id})
CALL (n) { DETACH DELETE n } IN TRANSACTIONS OF $batch ROWS
RETURN count(*) AS deleted
