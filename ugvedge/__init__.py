"""ugvedge core: settings, codecs, channel model, observation/action mapping, artifacts, protos.

The core imports nothing above it (DESIGN.md section 11).
"""

from ugvedge import grpc_runtime as _grpc_runtime  # noqa: F401 - before anything loads grpc

__version__ = "0.1.0"
