"""ProciGen-Video: synthetic human-object interaction videos with full 3D ground truth."""
