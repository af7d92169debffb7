// The operator console's live panel: the map's last frame, its writer lease (server clock, epoch ms), alive
// objects, and the commit times of its last $window frames (newest first) for the frame rate.
MATCH (m:Map {id: $map_id})
RETURN m.last_frame AS last_frame, m.lease_owner AS lease_owner, m.lease_expires AS lease_expires,
       timestamp() AS now_ms,
       COUNT { MATCH (o:Object {map_id: $map_id}) WHERE o.retired_frame IS NULL } AS n_objects,
       COLLECT {
         MATCH (f:Frame {map_id: $map_id})
         RETURN f.committed_at.epochMillis
         ORDER BY f.idx DESC
         LIMIT $window
       } AS recent_committed_ms
