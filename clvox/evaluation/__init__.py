"""Checks of what the pipeline produced: the swept-volume reference (what the voxels should hold
if the yarns were continuous volumes) and the accuracy metrics against it, grid-against-grid
comparison, a volume ray-caster of a grid, the GL-against-OpenCL agreement scenes and colour maps."""
