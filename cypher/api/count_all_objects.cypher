// Objects of every map (from the count store): the vector index's population, for the candidates to fetch.
MATCH (o:Object)
RETURN count(o) AS n
