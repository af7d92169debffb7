// Extend the lease when this owner still holds it (an expired lease nobody took over is still ours).
MATCH (m:Map {id: $map_id})
WITH m, timestamp() AS now, m.lease_owner AS holder, m.lease_expires AS prev_expires
WITH m, now, holder, prev_expires, holder = $owner AS granted
FOREACH (_ IN CASE WHEN granted THEN [1] ELSE [] END | SET m.lease_expires = now + $ttl_ms)
RETURN granted, holder, prev_expires, now, m.lease_expires AS expires
