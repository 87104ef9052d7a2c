"""The fV-SRN network: its configuration (shared by trainer, evaluator and kernels) and its PyTorch
module (training only)."""
