// Property types per relationship type, sampled from a few relationships of each type.
CALL db.relationshipTypes() YIELD relationshipType AS rel_type
CALL (rel_type) {
  OPTIONAL MATCH ()-[r:$(rel_type)]->()
  WITH r LIMIT $sample
  UNWIND CASE WHEN r IS NULL THEN [null] ELSE keys(r) END AS key
  RETURN key, collect(DISTINCT valueType(r[key])) AS types
}
RETURN rel_type, key AS property, types
ORDER BY rel_type, property
