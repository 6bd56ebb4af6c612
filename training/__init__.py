"""Gymnasium environments, rewards, two-phase PPO training, evaluation, sweeps and plots."""

import ugvedge  # noqa: F401 - gRPC runtime settings before grpc loads (grpc_runtime.py)
