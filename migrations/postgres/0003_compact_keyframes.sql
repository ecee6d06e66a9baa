-- placemap's schema in PostgreSQL, step 3: keyframe payloads in the
-- compact encoding (record version 4, src/store/compact.rs: some 50 KiB a
-- keyframe where version 3 took 490).
--
-- SQL cannot re-encode a payload, so this step only keeps the cursor the
-- server's re-encoding moves (src/store/postgres.rs, `reencode`): a batch
-- of payloads a transaction, each batch's rows, their placed records'
-- digests and this cursor committed together, so that a crash resumes at
-- the first batch it had not committed. Payloads of both versions read
-- meanwhile; new ones are written compact.
CREATE TABLE reencode (
    one boolean PRIMARY KEY DEFAULT true CHECK (one),
    -- the last payload re-encoded, by (map, id)
    map bigint NOT NULL DEFAULT -1,
    id bigint NOT NULL DEFAULT -1,
    done boolean NOT NULL DEFAULT false
);
INSERT INTO reencode DEFAULT VALUES;
