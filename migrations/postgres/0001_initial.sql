-- placemap's schema in PostgreSQL, step 1. Applied by the server at start-up
-- in one transaction under an advisory lock, and recorded in placemap_schema.
-- Ids come from one sequence, as sled's generate_id: ids grow, listings page
-- by them, and a keyframe takes its id before its work starts.

CREATE SEQUENCE placemap_ids;

CREATE TABLE maps (
    id bigint PRIMARY KEY,
    name text NOT NULL UNIQUE,
    sensor text NOT NULL,
    -- the map's schema (relocalizer and descriptor parameters), as TOML
    params text NOT NULL,
    created double precision NOT NULL
);

CREATE TABLE sessions (
    map bigint NOT NULL REFERENCES maps (id) ON DELETE CASCADE,
    id bigint NOT NULL,
    source text NOT NULL,
    created double precision NOT NULL,
    -- acknowledged keyframes; changed under this row's lock with each add
    keyframes bigint NOT NULL DEFAULT 0,
    -- only a complete session's keyframes are indexed
    complete boolean NOT NULL DEFAULT false,
    PRIMARY KEY (map, id)
);

-- The small placed record (pose, time, descriptor, digest: postcard, as in
-- sled) that an index rebuild reads; the bulk is in payloads.
CREATE TABLE keyframes (
    map bigint NOT NULL,
    id bigint NOT NULL,
    session bigint NOT NULL,
    placed bytea NOT NULL,
    PRIMARY KEY (map, id),
    FOREIGN KEY (map, session) REFERENCES sessions (map, id) ON DELETE CASCADE
);
CREATE INDEX keyframes_by_session ON keyframes (map, session, id);

-- A keyframe's stored bytes (session ‖ encoded record, as sled stores them,
-- so that a digest means the same on both) with their digest beside them.
CREATE TABLE payloads (
    map bigint NOT NULL,
    id bigint NOT NULL,
    digest text NOT NULL,
    bytes bytea NOT NULL,
    PRIMARY KEY (map, id),
    FOREIGN KEY (map, id) REFERENCES keyframes (map, id) ON DELETE CASCADE
);
-- float arrays do not compress: pglz would spend CPU on every write for
-- nothing, so the values are stored out of line as they are
ALTER TABLE payloads ALTER COLUMN bytes SET STORAGE EXTERNAL;

CREATE TABLE query_log (
    seq bigint PRIMARY KEY,
    entry bytea NOT NULL
);

-- The change feed replicas follow. seq is taken from change_head's single
-- row under its lock, so seqs increase in commit order.
CREATE TABLE change_head (
    one boolean PRIMARY KEY DEFAULT true CHECK (one),
    seq bigint NOT NULL
);
INSERT INTO change_head (seq) VALUES (0);

CREATE TABLE changes (
    seq bigint PRIMARY KEY,
    kind text NOT NULL CHECK (kind IN ('map_created', 'session_completed', 'map_deleted')),
    map bigint NOT NULL,
    map_name text NOT NULL,
    session bigint,
    -- Unix seconds at commit (clock_timestamp), for the change lag
    at double precision NOT NULL
);
