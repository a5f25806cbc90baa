"""Data: synthetic posed RGB-D sequences, readers for exported real datasets (ScanNet, 7-Scenes) and frame-NNNNNN folders (rgbd_folder)."""
