"""The simulator wing: rooms, PyBullet world, LiDAR, NavEnv, planner expert. Never imports learn/."""
