"""Training an asset's network (PyTorch): the trainer, where its samples come from, the CPU's fused
step, the quantisation-aware rate term, distributed runs, snapshots for a viewer, and the progress
events a run reports (docs/training.md)."""
