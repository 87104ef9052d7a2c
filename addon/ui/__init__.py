"""The sidebar panels of the 3D viewport's "Neural Volume" tab."""
