# Sourced by the edge measurement scripts (profile_edge.sh, edge_schedstat.sh,
# bench_edge_split.sh): one way to start `ugvedge edge` on free loopback ports and read them.
#   start_edge DIR NAME DB [EDGE ARGS...]  start it in the background (log DIR/NAME.log,
#                                          ready file DIR/NAME.ready.json); its pid -> EDGE_PIDS
#   edge_ports DIR NAME                    wait until it is ready; print "GRPC_PORT ADMIN_PORT"
EDGE_PIDS=()

start_edge() {
  local dir=$1 name=$2 db=$3
  shift 3
  rm -f "$dir/$name.ready.json"
  .venv/bin/ugvedge --log-level WARNING edge --host 127.0.0.1 --port 0 --admin-port 0 \
    --db "$db" --ready-file "$dir/$name.ready.json" "$@" > "$dir/$name.log" 2>&1 &
  EDGE_PIDS+=($!)
}

edge_ports() {
  local ready="$1/$2.ready.json"
  for _ in $(seq 600); do [[ -f "$ready" ]] && break; sleep 0.2; done
  [[ -f "$ready" ]] || { echo "edge $2 did not start; see $1/$2.log" >&2; return 1; }
  .venv/bin/python -c "import json,sys; r=json.load(open(sys.argv[1])); print(r['grpc_port'], r['admin_port'])" "$ready"
}
