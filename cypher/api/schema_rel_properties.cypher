// Live property types per relationship type (schema introspection for GET /schema).
CALL db.schema.relTypeProperties() YIELD relType, propertyName, propertyTypes
RETURN relType AS rel_type, propertyName AS property, propertyTypes AS types
