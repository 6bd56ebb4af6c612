"""PyBullet warehouse world of one UGV pair: robots, cargo box, LiDAR, world service."""

import ugvedge  # noqa: F401 - gRPC runtime settings before grpc loads (grpc_runtime.py)
