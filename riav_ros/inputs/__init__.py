"""Getting posed images in: image + camera_info + pose sync, TF trees (live and from bags), frame checks."""
