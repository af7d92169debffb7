// Delete every :ObjectVersion of a map, $batch per transaction (needs an auto-commit transaction); returns how
// many were deleted.
MATCH (n:ObjectVersion {map_id: $map_id})
CALL (n) { DETACH DELETE n } IN TRANSACTIONS OF $batch ROWS
RETURN count(*) AS deleted
