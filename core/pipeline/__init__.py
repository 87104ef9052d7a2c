"""`compress()`: from a volume and a size budget to a saved asset: the budget's split between
network and latent grid, the rate–distortion search, training, quantisation and evaluation."""
