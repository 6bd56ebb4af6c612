#!/usr/bin/env bash
# Regenerate the committed gRPC/protobuf Python code under ugvedge/v1/ from proto/ugvedge/v1/*.proto.
# Usage: scripts/gen_protos.sh [OUTDIR]   (OUTDIR defaults to the repository root)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
out=${1:-$root}
py=${PYTHON:-python}
mkdir -p "$out/ugvedge/v1"
"$py" -m grpc_tools.protoc -I "$root/proto" \
  --python_out="$out" --pyi_out="$out" --grpc_python_out="$out" \
  "$root"/proto/ugvedge/v1/*.proto
