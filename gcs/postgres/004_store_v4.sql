-- LIF ground-station store, schema version 4, for PostgreSQL: gcs/store.py _V4 (MIGRATIONS[3]):
-- the tracks a sharded station hands over to its neighbours (gcs/shards.py), one row per track near a border
-- per frame. Applies to a schema at version 3 only (checked first); one transaction (gcs/store_pg.py), as the
-- SQLite migration is. The swarm-wide track id sequence is not here: it lives in the global schema, which no
-- shard's version owns (gcs/store_pg.py creates it on first use).

DO $$
DECLARE
    v BIGINT;
BEGIN
    IF to_regclass('schema_version') IS NULL THEN
        RAISE EXCEPTION 'lif store: schema % has no schema_version table: apply 001_store_v1.sql first',
            current_schema();
    END IF;
    SELECT max(version) INTO v FROM schema_version;
    IF v IS DISTINCT FROM 3 THEN
        RAISE EXCEPTION 'lif store: version 4 applies to a schema at version 3; % is at version %',
            current_schema(), v;
    END IF;
END
$$;

CREATE TABLE handover (
    frame_id BIGINT NOT NULL REFERENCES frames (id) ON DELETE CASCADE,
    track_id BIGINT NOT NULL,
    t_us BIGINT NOT NULL,
    x DOUBLE PRECISION NOT NULL, y DOUBLE PRECISION NOT NULL,
    vx DOUBLE PRECISION NOT NULL, vy DOUBLE PRECISION NOT NULL,
    owned BIGINT NOT NULL CHECK (owned IN (0, 1)),
    PRIMARY KEY (frame_id, track_id)
);
CREATE INDEX handover_t_us ON handover (t_us);

INSERT INTO schema_version (version, applied_us)
VALUES (4, floor(extract(epoch FROM clock_timestamp()) * 1000000)::BIGINT);
