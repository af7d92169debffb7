// Take the map's single-writer lease when it is free, ours, or expired (server clock, epoch ms).
MATCH (m:Map {id: $map_id})
WITH m, timestamp() AS now, m.lease_owner AS prev_owner, m.lease_expires AS prev_expires
WITH m, now, prev_owner, prev_expires,
     prev_owner IS NULL OR prev_owner = $owner OR prev_expires <= now AS granted
FOREACH (_ IN CASE WHEN granted THEN [1] ELSE [] END |
  SET m.lease_owner = $owner, m.lease_expires = now + $ttl_ms)
RETURN granted, prev_owner, prev_expires, now, m.lease_expires AS expires
