#!/usr/bin/env bash
# Starts a throwaway PostgreSQL server on loopback for the store tests and benches, and
# prints its URL (postgres://commonfate:commonfate@127.0.0.1:PORT/postgres) on stdout.
# Installs Debian's postgresql package when no server binaries are found.
#
#   PGPORT   port to listen on (default 55432)
#   PGDIR    cluster directory (default: a new temporary directory)
#   PGFSYNC  on (default) or off; off only for throwaway test servers
#
# Stop it with: pg_ctl -D "$PGDIR/data" stop  (the directory is printed on stderr), or
# kill "$(head -1 "$PGDIR/data/postmaster.pid")".
set -euo pipefail
port="${PGPORT:-55432}"
if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
  echo "port $port on 127.0.0.1 is in use (a server left by an earlier run?): stop it, or set PGPORT" >&2
  exit 1
fi

bindir=""
for d in /usr/lib/postgresql/*/bin; do
  [ -x "$d/pg_ctl" ] && bindir="$d"
done
if [ -z "$bindir" ]; then
  echo "installing Debian's postgresql package" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql) >&2
  for d in /usr/lib/postgresql/*/bin; do
    [ -x "$d/pg_ctl" ] && bindir="$d"
  done
fi
if [ -z "$bindir" ]; then
  echo "no PostgreSQL server binaries under /usr/lib/postgresql/*/bin" >&2
  exit 1
fi

dir="${PGDIR:-$(mktemp -d /tmp/commonfate-pg.XXXXXX)}"
mkdir -p "$dir"
# initdb and postgres refuse to run as root: run them as the postgres user then.
as_owner=()
if [ "$(id -u)" = 0 ]; then
  id postgres >/dev/null 2>&1 || useradd --system --no-create-home postgres
  chown postgres "$dir"
  as_owner=(runuser -u postgres --)
fi
pwfile="$dir.pw"
echo commonfate >"$pwfile"
[ "${#as_owner[@]}" -gt 0 ] && chown postgres "$pwfile"
"${as_owner[@]}" "$bindir/initdb" -D "$dir/data" -U commonfate --pwfile="$pwfile" \
  --auth=scram-sha-256 -E UTF8 >/dev/null
rm -f "$pwfile"
if ! "${as_owner[@]}" "$bindir/pg_ctl" -D "$dir/data" -l "$dir/log" -w -o \
  "-h 127.0.0.1 -p $port -k $dir -c fsync=${PGFSYNC:-on} -c max_connections=400" start >/dev/null; then
  echo "PostgreSQL did not start; the end of its log ($dir/log):" >&2
  tail -n 20 "$dir/log" >&2 || true
  exit 1
fi
echo "PostgreSQL $("$bindir/postgres" --version | awk '{print $3}') on 127.0.0.1:$port, cluster $dir/data" >&2
echo "postgres://commonfate:commonfate@127.0.0.1:$port/postgres"
