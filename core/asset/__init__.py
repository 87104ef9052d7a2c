"""The neural asset on disk: the `.nvol` format (header, network, latent grids), the brick grid of
empty-space skipping, and the entropy coding of the latent grids (docs/asset-format.md)."""
