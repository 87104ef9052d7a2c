"""Reading the network back: point sampling of an asset (the CPU evaluator), decoding to dense
volumes and files, and the quality measures (PSNR over the source's range)."""
