-- LIF ground-station store, schema version 2, for PostgreSQL: gcs/store.py _V2 (MIGRATIONS[1]):
-- object velocities and the link from messages / statuses to their frame. Applies to a schema at version 1
-- only (checked first); one transaction (gcs/store_pg.py), as the SQLite migration is.

DO $$
DECLARE
    v BIGINT;
BEGIN
    IF to_regclass('schema_version') IS NULL THEN
        RAISE EXCEPTION 'lif store: schema % has no schema_version table: apply 001_store_v1.sql first',
            current_schema();
    END IF;
    SELECT max(version) INTO v FROM schema_version;
    IF v IS DISTINCT FROM 1 THEN
        RAISE EXCEPTION 'lif store: version 2 applies to a schema at version 1; % is at version %',
            current_schema(), v;
    END IF;
END
$$;

ALTER TABLE objects ADD COLUMN vx DOUBLE PRECISION NOT NULL DEFAULT 0.0;
ALTER TABLE objects ADD COLUMN vy DOUBLE PRECISION NOT NULL DEFAULT 0.0;
ALTER TABLE messages ADD COLUMN frame_id BIGINT REFERENCES frames (id) ON DELETE SET NULL;
ALTER TABLE uav_status ADD COLUMN frame_id BIGINT REFERENCES frames (id) ON DELETE SET NULL;
CREATE INDEX messages_frame ON messages (frame_id);
CREATE INDEX uav_status_frame ON uav_status (frame_id);

INSERT INTO schema_version (version, applied_us)
VALUES (2, floor(extract(epoch FROM clock_timestamp()) * 1000000)::BIGINT);
