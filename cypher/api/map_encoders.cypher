// The vision-language encoders of the database's maps, each once (the API's start-up warm-up): no summaries.
MATCH (m:Map)
WHERE m.encoder IS NOT NULL
RETURN DISTINCT m.encoder AS encoder
ORDER BY encoder
