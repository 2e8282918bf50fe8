"""Quick start: a twisted plain weave, resampled into slices on the default OpenCL device.

    python examples/quickstart.py
"""
import clvox
scene = clvox.generate.plain_weave(warps=16, wefts=16, spacing=1.0, radius=0.25, twist=6.0,
                                   profile=clvox.SliceProfile.plies(3, 40, res=64))
slices = clvox.make_slices(scene, samples_per_segment=25)
print(scene)
print(slices, {k: f"{v * 1e3:.1f} ms" for k, v in slices.timings.items()})
lo, hi = slices.bounds()
print("slice bounds:", lo.round(3), hi.round(3))
