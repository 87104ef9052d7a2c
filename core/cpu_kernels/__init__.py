"""The numba kernels of the CPU path: the network's forward pass (the evaluator), the trainer's fused
step, the rate term's gradient, and the LLVM micro-kernels they multiply with."""
