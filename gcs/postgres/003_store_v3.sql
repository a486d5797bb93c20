-- LIF ground-station store, schema version 3, for PostgreSQL: gcs/store.py _V3 (MIGRATIONS[2]):
-- the signed link's last timestamp per (link_id, sysid, compid) stream, so that a restarted station rejects
-- replays of what it stored. Applies to a schema at version 2 only (checked first); one transaction
-- (gcs/store_pg.py), as the SQLite migration is.

DO $$
DECLARE
    v BIGINT;
BEGIN
    IF to_regclass('schema_version') IS NULL THEN
        RAISE EXCEPTION 'lif store: schema % has no schema_version table: apply 001_store_v1.sql first',
            current_schema();
    END IF;
    SELECT max(version) INTO v FROM schema_version;
    IF v IS DISTINCT FROM 2 THEN
        RAISE EXCEPTION 'lif store: version 3 applies to a schema at version 2; % is at version %',
            current_schema(), v;
    END IF;
END
$$;

CREATE TABLE signing_streams (
    link_id BIGINT NOT NULL CHECK (link_id BETWEEN 0 AND 255),
    sysid BIGINT NOT NULL CHECK (sysid BETWEEN 0 AND 255),
    compid BIGINT NOT NULL CHECK (compid BETWEEN 0 AND 255),
    timestamp_10us BIGINT NOT NULL CHECK (timestamp_10us >= 0),
    PRIMARY KEY (link_id, sysid, compid)
);

INSERT INTO schema_version (version, applied_us)
VALUES (3, floor(extract(epoch FROM clock_timestamp()) * 1000000)::BIGINT);
