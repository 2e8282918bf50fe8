"""Plain data of the pipeline, imported by every stage and importing no device code: the scene
and its slice profile, cameras and lights, slices, sparse grids, images, the rasterization rules
(sample patterns, fixed point) and the stats of a voxelization."""
