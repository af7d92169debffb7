// Cosine vector index over the objects' indexed embedding copies (text queries); dimension = encoder's.
// It indexes Object.embedding_indexed, not the exact Object.embedding: the copy is rewritten only when the
// exact embedding has drifted from it (see EMBEDDING_REFRESH_COSINE in service/store/schema.py).
// ef_construction is lowered from Lucene's 100 (see HNSW_EF_CONSTRUCTION in service/store/schema.py).
CREATE VECTOR INDEX object_embedding IF NOT EXISTS
FOR (o:Object) ON (o.embedding_indexed)
OPTIONS {indexConfig: {
  `vector.dimensions`: $dim,
  `vector.similarity_function`: 'cosine',
  `vector.hnsw.m`: $hnsw_m,
  `vector.hnsw.ef_construction`: $ef_construction
}}
