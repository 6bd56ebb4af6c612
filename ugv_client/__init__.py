"""The on-board stack of one UGV: Robot interface, PointNet++ encoder, client loop."""
