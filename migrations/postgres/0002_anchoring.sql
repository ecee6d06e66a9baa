-- placemap's schema in PostgreSQL, step 2: sessions in their own odometry
-- frame, anchored into the map frame after they complete.

-- An odometry session's anchor record (state, closures kept, the session
-- frame in the map frame; postcard, as sled stores it). NULL for a
-- session uploaded in the map frame.
ALTER TABLE sessions ADD COLUMN anchor bytea;

-- The loop closures a session's last anchoring found, kept or not, as one
-- value (postcard), written in the transaction that writes its poses.
CREATE TABLE loop_closures (
    map bigint NOT NULL,
    session bigint NOT NULL,
    closures bytea NOT NULL,
    PRIMARY KEY (map, session),
    FOREIGN KEY (map, session) REFERENCES sessions (map, id) ON DELETE CASCADE
);

-- An anchored session is a change replicas follow: they index it then.
ALTER TABLE changes DROP CONSTRAINT changes_kind_check;
ALTER TABLE changes ADD CONSTRAINT changes_kind_check
    CHECK (kind IN ('map_created', 'session_completed', 'session_anchored', 'map_deleted'));
