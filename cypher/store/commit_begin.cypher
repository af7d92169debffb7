CYPHER replan=skip
// First statement of a frame commit (every value in one map parameter, see commit_layers): write-locks the Map node (so commits and lease changes of one map
// serialise) and reads what the commit must check: order, an earlier commit of this index, the lease.
MATCH (m:Map {id: $commit.map_id})
SET m.commit_lock = $commit.frame_idx
REMOVE m.commit_lock
WITH m
OPTIONAL MATCH (f:Frame {uid: $commit.frame_uid})
RETURN m.last_frame AS last_frame, m.next_object_seq AS next_object_seq, m.lease_owner AS lease_owner,
       m.lease_expires AS lease_expires, timestamp() AS now, f.delta_hash AS frame_hash
