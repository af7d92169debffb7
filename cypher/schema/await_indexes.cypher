// Wait until every index is online (a fresh index populates in the background).
CALL db.awaitIndexes($timeout_s)
