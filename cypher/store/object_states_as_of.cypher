// The map as of frame $n as the mapper had it then: each object alive after frame n with its state as of n,
// which is the latest :ObjectVersion at or before n (commit_layers writes one per object per frame that
// changes it). An object not changed since n is read from its own node (its version would be the same).
// Cost: one index seek per object changed after n. An object changed after n with no version at or before n
// (a map written before versions were kept) comes back with a null first_frame: the caller refuses the read
// rather than leave the object out.
MATCH (o:Object {map_id: $map_id})
WHERE o.first_frame <= $n AND (o.retired_frame IS NULL OR o.retired_frame > $n)
CALL (o) {
  WITH o WHERE o.updated_frame <= $n
  RETURN o.first_frame AS first_frame, o.last_frame AS last_frame, o.n_obs AS n_obs,
         [o.centroid.x, o.centroid.y, o.centroid.z] AS centroid, o.bbox_min AS bbox_min, o.bbox_max AS bbox_max,
         o.n_voxels AS n_voxels, o.embedding AS embedding, null AS embedding_bytes
  UNION
  WITH o WHERE NOT coalesce(o.updated_frame <= $n, false)
  OPTIONAL MATCH (v:ObjectVersion {object_id: o.id})
  WHERE v.frame_idx <= $n
  WITH v ORDER BY v.frame_idx DESC LIMIT 1
  RETURN v.first_frame AS first_frame, v.last_frame AS last_frame, v.n_obs AS n_obs, v.centroid AS centroid,
         v.bbox_min AS bbox_min, v.bbox_max AS bbox_max, v.n_voxels AS n_voxels, null AS embedding,
         v.embedding AS embedding_bytes
}
RETURN o.id AS id, first_frame, last_frame, n_obs, centroid, bbox_min, bbox_max, n_voxels, embedding,
       embedding_bytes,
       COLLECT {
         MATCH (src:Object)-[ms:MERGED_INTO*1..]->(o)
         WHERE all(r IN ms WHERE r.frame <= $n)
         RETURN src.id
       } AS absorbed
