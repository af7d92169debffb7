// Cosine vector index over the objects' vision-language embeddings (text queries); dimension = encoder's.
CREATE VECTOR INDEX object_embedding IF NOT EXISTS
FOR (o:Object) ON (o.embedding)
OPTIONS {indexConfig: {`vector.dimensions`: $dim, `vector.similarity_function`: 'cosine'}}
