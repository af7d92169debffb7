// One committed frame: what it created and updated (stored on the Frame when committed).
MATCH (f:Frame {uid: $frame_uid})
RETURN f.idx AS idx, f.created AS created, f.updated AS updated
