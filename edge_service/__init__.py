"""The edge server: gRPC offloading, pair coordination, batched policies, admin API, store."""

import ugvedge  # noqa: F401 - gRPC runtime settings before grpc loads (grpc_runtime.py)
