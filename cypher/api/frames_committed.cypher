// Committed frames per map (Prometheus gauge).
MATCH (f:Frame)
RETURN f.map_id AS map_id, count(f) AS frames
