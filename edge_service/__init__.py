"""The edge server: gRPC offloading, pair coordination, batched policies, admin API, store."""
