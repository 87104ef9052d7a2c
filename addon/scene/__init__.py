"""A neural volume in the .blend: its objects, their placement, sequence timing, and where its
asset and source files are (embedded or beside the .blend)."""
