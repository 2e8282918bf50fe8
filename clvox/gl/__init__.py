"""The GL runtime the GL builds (:mod:`clvox.voxelizer.gl`, :mod:`clvox.compositor.gl`) share: a
headless EGL context through moderngl (:mod:`.context`) and the probes of what the GL
implementation does with ties, centroids and sample positions (:mod:`.probe`)."""
