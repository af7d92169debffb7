// What is on the table? Live predicate edges to an object whose best label is a kind of table.
MATCH (x:Object {map_id: $map_id})-[r:STANDING_ON|LYING_ON|INSIDE]->(t:Object {map_id: $map_id})
WHERE t.label IN ['table', 'desk', 'coffee table', 'dining table', 'end table']
  AND x.retired_frame IS NULL AND r.retired_frame IS NULL
RETURN t.id AS table, t.label AS table_label, x.id AS thing, x.label AS label, type(r) AS how
ORDER BY table, thing
