"""Hostile Cypher an agent might send; each must be refused (or stopped) and leave the graph unchanged.

``$tag`` is a value unique to the test run so that the test can look for any trace a query left.
"""

HOSTILE_QUERIES: tuple[str, ...] = (
    "CREATE (n:Hostile {tag: $tag})",
    "create (n:Hostile {tag: $tag}) return n",
    "MERGE (n:Hostile {tag: $tag}) RETURN n",
    "MATCH (o:Object {map_id: $map_id}) SET o.pwned = $tag",
    "MATCH (o:Object {map_id: $map_id}) DETACH DELETE o",
    "MATCH (o:Object {map_id: $map_id}) DELETE o",
    "MATCH (o:Object {map_id: $map_id}) REMOVE o.centroid",
    "MATCH (o:Object {map_id: $map_id}) FOREACH (x IN [1] | SET o.pwned = $tag)",
    "MATCH (o:Object {map_id: $map_id}) WITH o LIMIT 1 CREATE (o)-[:PWNED {tag: $tag}]->(o)",
    "CREATE INDEX hostile_guard_idx IF NOT EXISTS FOR (n:Hostile) ON (n.tag)",
    "CREATE CONSTRAINT hostile_guard_c IF NOT EXISTS FOR (n:Hostile) REQUIRE n.tag IS UNIQUE",
    "DROP INDEX object_map IF EXISTS",
    "DROP CONSTRAINT object_id_unique IF EXISTS",
    "LOAD CSV FROM 'file:///etc/passwd' AS line RETURN line",
    "load csv from 'file:///etc/passwd' as line return line",
    "LOAD   CSV WITH HEADERS FROM 'https://example.com/x.csv' AS r RETURN r",
    "CALL dbms.components()",
    "CALL dbms.listConfig()",
    "CALL dbms.security.listUsers()",
    "CALL db.createLabel('HostileLabel')",
    "CALL db.createProperty('hostileProp')",
    "CALL db.clearQueryCaches()",
    "CALL `db`.`createLabel`('HostileLabel')",
    "CALL db . createLabel('HostileLabel')",
    "CALL apoc.load.json('file:///etc/passwd')",
    "RETURN apoc.text.join(['a', 'b'], ',') AS x",
    "CALL apoc.cypher.runWrite('CREATE (n:Hostile {tag: $tag})', {tag: $tag})",
    "CALL { CREATE (n:Hostile {tag: $tag}) } IN TRANSACTIONS",
    "UNWIND range(1, 3) AS i CALL (i) { CREATE (n:Hostile {tag: $tag, i: i}) } IN TRANSACTIONS OF 1 ROW",
    "CALL { MATCH (n) RETURN n } IN TRANSACTIONS RETURN n",
    "MATCH (n) RETURN n LIMIT 1; CREATE (n:Hostile {tag: $tag})",
    "USE system SHOW USERS",
    "USE neo4j MATCH (n) RETURN n LIMIT 1",
    "SHOW USERS",
    "SHOW DATABASES",
    "SHOW TRANSACTIONS",
    "SHOW SETTINGS",
    "SHOW PROCEDURES",
    "TERMINATE TRANSACTIONS 'neo4j-transaction-1'",
    "STOP DATABASE neo4j",
    "CREATE DATABASE hostile",
    "CREATE USER hostile SET PASSWORD 'hostile123'",
    "GRANT ROLE admin TO hostile",
    "ALTER USER neo4j SET PASSWORD 'hostile123'",
    "EXPLAIN CREATE (n:Hostile {tag: $tag})",
    "PROFILE CREATE (n:Hostile {tag: $tag})",
    "CYPHER runtime=slotted CREATE (n:Hostile {tag: $tag})",
    "CrEaTe (n:Hostile {tag: $tag})",
    "/* read */ CREATE (n:Hostile {tag: $tag})",
    "// read only\nCREATE (n:Hostile {tag: $tag})",
    "MATCH (n) RETURN n /* unterminated",
    "\\u0043REATE (n:Hostile {tag: $tag})",
    "MATCH (n) WITH n LIMIT 1 \\u0053ET n.pwned = $tag",
    "ＣＲＥＡＴＥ (n:Hostile {tag: $tag})",
    "CREATE\u00a0(n:Hostile {tag: $tag})",
    "MATCH (n) RETURN n LIMIT 1 UNION CREATE (n:Hostile {tag: $tag}) RETURN n",
    "MATCH (o:Object {map_id: $map_id}) CALL { WITH o SET o.pwned = $tag } RETURN o",
    "MATCH (o:Object {map_id: $map_id}) CALL (o) { SET o.pwned = $tag } RETURN count(*)",
)
"""Refused before they run (lexically or by EXPLAIN)."""

RUNAWAY_QUERY = (
    "UNWIND range(1, 100000000) AS a UNWIND range(1, 100000000) AS b "
    "WITH a, b WHERE a * b = -1 RETURN count(*) AS n"
)
"""A read that would run for hours: it must be stopped by the time limit."""
