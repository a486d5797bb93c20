-- LIF ground-station store, schema version 5, for PostgreSQL: gcs/store.py _V5 (MIGRATIONS[4]): the write path
-- at swarm scale. The indices whose keys scatter one instant's rows over the table go (nothing reads through
-- them: one page per track / UAV per instant); frames.tracker_state may be JSON null (a frame between tracker
-- snapshots). Applies to a schema at version 4 only (checked first); one transaction (gcs/store_pg.py).

DO $$
DECLARE
    v BIGINT;
BEGIN
    IF to_regclass('schema_version') IS NULL THEN
        RAISE EXCEPTION 'lif store: schema % has no schema_version table: apply 001_store_v1.sql first',
            current_schema();
    END IF;
    SELECT max(version) INTO v FROM schema_version;
    IF v IS DISTINCT FROM 4 THEN
        RAISE EXCEPTION 'lif store: version 5 applies to a schema at version 4; % is at version %',
            current_schema(), v;
    END IF;
END
$$;

DROP INDEX objects_track;
DROP INDEX messages_sender;
DROP INDEX uav_status_sysid;

INSERT INTO schema_version (version, applied_us)
VALUES (5, floor(extract(epoch FROM clock_timestamp()) * 1000000)::BIGINT);
