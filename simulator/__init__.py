"""PyBullet warehouse world of one UGV pair: robots, cargo box, LiDAR, world service."""
