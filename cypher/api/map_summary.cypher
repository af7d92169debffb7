// One map's last committed frame and number of alive objects.
MATCH (m:Map {id: $map_id})
RETURN m.last_frame AS last_frame,
       COUNT { MATCH (o:Object {map_id: $map_id}) WHERE o.retired_frame IS NULL } AS n_objects
