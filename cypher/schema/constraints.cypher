// Uniqueness constraints on every id and the range/point indexes the store and API queries filter on.
// Applied by MapStore.apply_schema(); every statement is idempotent (IF NOT EXISTS).
CREATE CONSTRAINT map_id_unique IF NOT EXISTS FOR (m:Map) REQUIRE m.id IS UNIQUE;
CREATE CONSTRAINT frame_uid_unique IF NOT EXISTS FOR (f:Frame) REQUIRE f.uid IS UNIQUE;
CREATE CONSTRAINT segment_id_unique IF NOT EXISTS FOR (s:Segment) REQUIRE s.id IS UNIQUE;
CREATE CONSTRAINT object_id_unique IF NOT EXISTS FOR (o:Object) REQUIRE o.id IS UNIQUE;
CREATE CONSTRAINT schema_version_id_unique IF NOT EXISTS FOR (v:SchemaVersion) REQUIRE v.id IS UNIQUE;
CREATE INDEX frame_map_idx IF NOT EXISTS FOR (f:Frame) ON (f.map_id, f.idx);
CREATE INDEX segment_map_frame IF NOT EXISTS FOR (s:Segment) ON (s.map_id, s.frame_idx);
CREATE INDEX object_map IF NOT EXISTS FOR (o:Object) ON (o.map_id);
CREATE INDEX object_map_first_frame IF NOT EXISTS FOR (o:Object) ON (o.map_id, o.first_frame);
CREATE INDEX object_version_frame IF NOT EXISTS FOR (v:ObjectVersion) ON (v.object_id, v.frame_idx);
CREATE INDEX object_version_map IF NOT EXISTS FOR (v:ObjectVersion) ON (v.map_id);
CREATE POINT INDEX object_centroid IF NOT EXISTS FOR (o:Object) ON (o.centroid);
