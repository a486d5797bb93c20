-- LIF ground-station store, schema version 6, for PostgreSQL: gcs/store.py _V6 (MIGRATIONS[5]): one row per
-- instant for its objects, the columns as arrays (bigint[] / double precision[], seen_by one jsonb list of
-- lists), sorted by track id, instead of one row per object (at 200 UAVs ~4,000 rows per instant, each with a
-- PostGIS footprint computed and indexed by the server). unnest(...) WITH ORDINALITY gives the rows in SQL.
-- The objects of v1-v5 frames move into blocks, then the objects table goes (with what depends on it:
-- rerun deploy/scale/postgres/100_global.sql afterwards, which reads the blocks). Applies to a schema at
-- version 5 only (checked first); one transaction (gcs/store_pg.py), as the SQLite migration is.

DO $$
DECLARE
    v BIGINT;
BEGIN
    IF to_regclass('schema_version') IS NULL THEN
        RAISE EXCEPTION 'lif store: schema % has no schema_version table: apply 001_store_v1.sql first',
            current_schema();
    END IF;
    SELECT max(version) INTO v FROM schema_version;
    IF v IS DISTINCT FROM 5 THEN
        RAISE EXCEPTION 'lif store: version 6 applies to a schema at version 5; % is at version %',
            current_schema(), v;
    END IF;
END
$$;

CREATE TABLE object_blocks (
    frame_id BIGINT PRIMARY KEY REFERENCES frames (id) ON DELETE CASCADE,
    n BIGINT NOT NULL CHECK (n >= 0),
    max_track_id BIGINT,
    track_id BIGINT[] NOT NULL,
    x DOUBLE PRECISION[] NOT NULL, y DOUBLE PRECISION[] NOT NULL, z DOUBLE PRECISION[] NOT NULL,
    l DOUBLE PRECISION[] NOT NULL, w DOUBLE PRECISION[] NOT NULL, h DOUBLE PRECISION[] NOT NULL,
    yaw DOUBLE PRECISION[] NOT NULL,
    score DOUBLE PRECISION[] NOT NULL,
    seen_by JSONB NOT NULL,
    vx DOUBLE PRECISION[] NOT NULL, vy DOUBLE PRECISION[] NOT NULL
);

INSERT INTO object_blocks (frame_id, n, max_track_id, track_id, x, y, z, l, w, h, yaw, score, seen_by, vx, vy)
SELECT frame_id, count(*), max(track_id), array_agg(track_id ORDER BY track_id), array_agg(x ORDER BY track_id),
       array_agg(y ORDER BY track_id), array_agg(z ORDER BY track_id), array_agg(l ORDER BY track_id),
       array_agg(w ORDER BY track_id), array_agg(h ORDER BY track_id), array_agg(yaw ORDER BY track_id),
       array_agg(score ORDER BY track_id), jsonb_agg(seen_by ORDER BY track_id), array_agg(vx ORDER BY track_id),
       array_agg(vy ORDER BY track_id)
FROM objects GROUP BY frame_id;

DROP TABLE objects CASCADE;

INSERT INTO schema_version (version, applied_us)
VALUES (6, floor(extract(epoch FROM clock_timestamp()) * 1000000)::BIGINT);
