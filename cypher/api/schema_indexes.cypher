// Names and kinds of the indexes agents can use (entityType: NODE or RELATIONSHIP, for the token lookups).
SHOW INDEXES YIELD name, type, entityType, labelsOrTypes, properties, state
RETURN name, type, entityType AS entity, labelsOrTypes AS labels, properties, state
ORDER BY name
