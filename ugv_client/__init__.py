"""The on-board stack of one UGV: Robot interface, PointNet++ encoder, client loop."""

import ugvedge  # noqa: F401 - gRPC runtime settings before grpc loads (grpc_runtime.py)
