"""Generated protobuf and gRPC code (scripts/gen_protos.sh); do not edit by hand."""
