// The configuration of the object embedding index, if it exists.
SHOW VECTOR INDEXES YIELD name, state, options, properties
WHERE name = $name
RETURN name, state, options.indexConfig.`vector.dimensions` AS dim,
       options.indexConfig.`vector.similarity_function` AS similarity, properties
