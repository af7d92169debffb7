"""The mapping backend: two-stage association, object state, predicates (Sections 3.3 and 4 of the paper).

Pure numpy/scipy; torch only for the optional predicate GNN. Never imports the store or the API.
"""
