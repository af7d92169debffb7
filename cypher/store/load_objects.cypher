// Eviction's read-back (service.mapping.eviction), in one statement: the stored working state of these alive
// objects of a map, by id (the uniqueness index on Object.id), with the columns of load_state_objects, and per
// object its live predicates with both ends alive as [subject, predicate, object, score, source] (one between
// two of them comes twice; the caller keeps one).
UNWIND $ids AS id
MATCH (o:Object {id: id})
WHERE o.map_id = $map_id AND o.retired_frame IS NULL
RETURN o.id AS id, o.state AS state, o.voxels AS voxels,
       CASE WHEN o.state IS NULL THEN o {.first_frame, .last_frame, .n_obs, .weight, .bbox_min, .bbox_max,
         .descriptor, .dense, .embedding, .observed_runs,
         centroid: [o.centroid.x, o.centroid.y, o.centroid.z]} END AS legacy,
       [(o)-[r]-(x:Object) WHERE type(r) IN $predicate_types AND r.retired_frame IS NULL
          AND x.retired_frame IS NULL | [startNode(r).id, type(r), endNode(r).id, r.score, r.source]] AS predicates
