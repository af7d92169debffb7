// Record the recording a map is made from, the first time; returns what the map holds (the caller compares).
MATCH (m:Map {id: $map_id})
SET m.source_format = coalesce(m.source_format, $format),
    m.source_path = coalesce(m.source_path, $path),
    m.source_fingerprint = coalesce(m.source_fingerprint, $fingerprint),
    m.source_intrinsics = coalesce(m.source_intrinsics, $intrinsics),
    m.source_size = coalesce(m.source_size, $size)
RETURN m.source_format AS format, m.source_path AS path, m.source_fingerprint AS fingerprint,
       m.source_intrinsics AS intrinsics, m.source_size AS size
