"""The `ugvedge` command line: imports everything, imported by nothing."""

import ugvedge  # noqa: F401 - gRPC runtime settings before grpc loads (grpc_runtime.py)
