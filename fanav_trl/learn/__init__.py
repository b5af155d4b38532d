"""The learning wing: datasets, ratio replay, failure-aware IQL. Never imports sim/ (no PyBullet)."""
