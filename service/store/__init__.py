"""The graph store: Neo4j access, the schema, per-frame commits, history and leases. Never imports torch."""
