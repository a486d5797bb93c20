#!/usr/bin/env bash
# Bring one ground-station shard's PostgreSQL schema to the newest store version, one version per
# transaction, as gcs/store.py does for an SQLite file (deploy/scale/SCALE.md).
#
#   deploy/scale/postgres/migrate.sh SCHEMA        e.g. lif_shard_a
#
# Connection: the usual libpq environment (PGHOST, PGPORT, PGUSER, PGDATABASE, PGPASSWORD or ~/.pgpass).
# A schema newer than these files is refused and left unchanged.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
schema="${1:?usage: migrate.sh SCHEMA (e.g. lif_shard_a)}"
if [[ ! "$schema" =~ ^[a-z_][a-z0-9_]*$ ]]; then
  echo "migrate.sh: schema name '$schema' must be lower-case letters, digits and _" >&2
  exit 2
fi
shopt -s nullglob
files=("$here"/0[0-9][0-9]_store_v*.sql)
newest=${#files[@]}
if [ "$newest" -eq 0 ]; then
  echo "migrate.sh: no 0NN_store_vN.sql files beside it in $here" >&2
  exit 2
fi

psql -X -q -v ON_ERROR_STOP=1 -c "SET client_min_messages TO warning" -c "CREATE SCHEMA IF NOT EXISTS $schema"
export PGOPTIONS="-c search_path=$schema"
has_table=$(psql -X -tA -v ON_ERROR_STOP=1 -c "SELECT to_regclass('schema_version') IS NOT NULL")
version=0
if [ "$has_table" = t ]; then
  version=$(psql -X -tA -v ON_ERROR_STOP=1 -c "SELECT coalesce(max(version), 0) FROM schema_version")
fi
if [ "$version" -gt "$newest" ]; then
  echo "migrate.sh: $schema is at store version $version, newer than these files ($newest): upgrade lif" >&2
  exit 3
fi
for ((v = version + 1; v <= newest; v++)); do
  f="${files[v - 1]}"
  psql -X -q -v ON_ERROR_STOP=1 -f "$f"
  echo "migrate.sh: $schema -> version $v ($(basename "$f"))"
done
echo "migrate.sh: $schema is at store version $newest"
