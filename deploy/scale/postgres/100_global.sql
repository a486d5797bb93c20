-- The swarm-wide picture over every ground-station shard's store (deploy/scale/SCALE.md, "Sharding").
-- Not part of the store's versioned schema: it only reads the shard schemas, so it is dropped and rebuilt
-- whenever the layout (deploy/scale/shards.toml) changes. Rerunning it is safe. One transaction.
--
-- lif_global.shards is deploy/scale/shards.toml's [[shard]] tables (tests/test_scale_configs.py checks
-- that they agree). A shard owns the objects whose centre lies in its core rectangle (half-open); the
-- cores do not overlap, so lif_global.owned_objects holds every object of an instant exactly once,
-- although neighbouring shards both aggregate the objects near their common border.

BEGIN;

CREATE SCHEMA IF NOT EXISTS lif_global;
DROP VIEW IF EXISTS lif_global.owned_objects;
DROP TABLE IF EXISTS lif_global.shards;

CREATE TABLE lif_global.shards (
    name TEXT PRIMARY KEY,
    pg_schema TEXT NOT NULL UNIQUE,
    core_x_min_m DOUBLE PRECISION NOT NULL,
    core_x_max_m DOUBLE PRECISION NOT NULL,
    core_y_min_m DOUBLE PRECISION NOT NULL,
    core_y_max_m DOUBLE PRECISION NOT NULL,
    CHECK (core_x_min_m < core_x_max_m AND core_y_min_m < core_y_max_m)
);
INSERT INTO lif_global.shards (name, pg_schema, core_x_min_m, core_x_max_m, core_y_min_m, core_y_max_m) VALUES
    ('a', 'lif_shard_a', -1102.4, 0.0, -602.4, 602.4),
    ('b', 'lif_shard_b', 0.0, 1102.4, -602.4, 602.4);

-- One SELECT per shard schema (a view cannot take the schema name from a table); each instant's objects are
-- one row of arrays in a shard's object_blocks (store version 6), unnested here into one row per object.
-- t_us: the shard's instant (Unix microseconds); two shards' instants for the same capture differ by at
-- most the capture-time tolerance (100 ms), because each shard opens an instant at the first UAV frame it hears.
CREATE VIEW lif_global.owned_objects AS
SELECT s.name AS shard, f.t_us, b.frame_id, o.track_id, o.x, o.y, o.z, o.l, o.w, o.h, o.yaw, o.score,
       b.seen_by -> (o.k::int - 1) AS seen_by, o.vx, o.vy
FROM lif_shard_a.object_blocks b
CROSS JOIN LATERAL unnest(b.track_id, b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, b.score, b.vx, b.vy)
    WITH ORDINALITY AS o (track_id, x, y, z, l, w, h, yaw, score, vx, vy, k)
JOIN lif_shard_a.frames f ON f.id = b.frame_id
JOIN lif_global.shards s ON s.name = 'a'
WHERE o.x >= s.core_x_min_m AND o.x < s.core_x_max_m AND o.y >= s.core_y_min_m AND o.y < s.core_y_max_m
UNION ALL
SELECT s.name AS shard, f.t_us, b.frame_id, o.track_id, o.x, o.y, o.z, o.l, o.w, o.h, o.yaw, o.score,
       b.seen_by -> (o.k::int - 1) AS seen_by, o.vx, o.vy
FROM lif_shard_b.object_blocks b
CROSS JOIN LATERAL unnest(b.track_id, b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, b.score, b.vx, b.vy)
    WITH ORDINALITY AS o (track_id, x, y, z, l, w, h, yaw, score, vx, vy, k)
JOIN lif_shard_b.frames f ON f.id = b.frame_id
JOIN lif_global.shards s ON s.name = 'b'
WHERE o.x >= s.core_x_min_m AND o.x < s.core_x_max_m AND o.y >= s.core_y_min_m AND o.y < s.core_y_max_m;

COMMIT;
