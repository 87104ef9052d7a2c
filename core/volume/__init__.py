"""Volumes and where they come from: the `Volume` type (voxels plus placement), the file readers and
writers (.raw, .npy, .npz, .vdb) and time-varying sequences of such files."""
