/* The grid of one voxelization as the voxelizer's kernels take it: one struct, passed by value to
 * occupancy and rasterize_pass instead of the same scalars to both. Defined once here; the host
 * mirror is clvox.voxelizer.occupancy.GRID_PARAMS (a numpy structured dtype, built from
 * clvox.types.raster.PassRaster: float32 values rounded once from float64), and
 * tests/voxelizer/test_grid_params.py checks that their sizes and offsets agree. Every field is
 * 4 bytes, so neither side pads. World units; the grid's origin is its lower corner.
 */
#ifndef CLVOX_GRID_PARAMS_CL
#define CLVOX_GRID_PARAMS_CL

typedef struct {
    float ox, oy, oz;  /* grid origin */
    float inv_h;       /* 1 / voxel size */
    float hx, hy, hz;  /* the grid's upper corner */
    float cull_margin; /* one voxel: slices farther outside the grid are culled */
    int nx, ny, nz;    /* voxels per axis */
    int bshift;        /* log2 of the block size */
    int cx, cy, cz;    /* blocks per axis (the page table's shape) */
    int scale;         /* raster pixels per voxel side (raster_scale) */
    float block_w;     /* block side */
    float inv_pix;     /* raster_scale / voxel size: world to window coordinates */
} grid_params;

#endif
