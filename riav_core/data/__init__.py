"""Data: synthetic posed RGB-D sequences and readers for exported real datasets (ScanNet, 7-Scenes)."""
