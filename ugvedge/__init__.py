"""ugvedge core: settings, codecs, channel model, observation/action mapping, artifacts, protos.

The core imports nothing above it (DESIGN.md section 11).
"""

__version__ = "0.1.0"
