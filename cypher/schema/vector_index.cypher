// Cosine vector index over the objects' vision-language embeddings (text queries); dimension = encoder's.
// ef_construction is lowered from Lucene's 100 (see HNSW_EF_CONSTRUCTION in service/store/repository.py).
CREATE VECTOR INDEX object_embedding IF NOT EXISTS
FOR (o:Object) ON (o.embedding)
OPTIONS {indexConfig: {
  `vector.dimensions`: $dim,
  `vector.similarity_function`: 'cosine',
  `vector.hnsw.m`: $hnsw_m,
  `vector.hnsw.ef_construction`: $ef_construction
}}
