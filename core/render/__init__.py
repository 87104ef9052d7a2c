"""Direct volume rendering on the CPU, from an asset or a plain grid: cameras, transfer functions,
shading, the wavefront ray marcher, image files and image metrics (docs/rendering.md)."""
