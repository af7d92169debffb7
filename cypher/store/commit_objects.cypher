// Full new state of every object created, updated or retired by the frame (absent properties: removed).
UNWIND $rows AS row
MERGE (o:Object {id: row.id})
SET o += row.props, o.centroid = point({x: row.cx, y: row.cy, z: row.cz})
RETURN count(o) AS written
