// Give the lease back, only when this owner holds it.
MATCH (m:Map {id: $map_id})
WITH m, m.lease_owner = $owner AS released
FOREACH (_ IN CASE WHEN released THEN [1] ELSE [] END | REMOVE m.lease_owner, m.lease_expires)
RETURN released
