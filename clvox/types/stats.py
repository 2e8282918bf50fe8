"""What a voxelization did (``SparseGrid.meta`` of :func:`clvox.voxelize`): its settings, the
counts of every stage and the seconds each took, one record for every build.

:class:`VoxelizeStats` is also a read-only mapping with the keys of the ``meta`` dict it replaces:
its fields (``"fragments"``, ``"blocks_kept"``, ...; fields that do not apply to a build are None
and left out), the rasterization settings (``"msaa"``, ``"interpolation"``, ``"axes"``,
``"raster_scale"``, ``"density_mode"``, ``"rules"``: the GL rule set followed), ``"fixed_point_headroom"``,
``"time_<stage>"`` for each entry of ``times``, ``"notes"`` (warnings about the result, e.g. a voxel
larger than the yarns; only when there are some) and the build's own figures in ``extra`` (chunk
boxes, the GL layout, ...).
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields

from .raster import FIXED_POINT_BITS, RasterSettings, fixed_point_headroom


@dataclass
class VoxelizeStats(Mapping):
    """Settings, counts (slices, blocks, fragments, raster pixels) and stage seconds of one
    voxelization or one chunk of it. ``times``: seconds per stage (device time where the build
    measures it with profiling events, see the builds); ``notes``: warnings about the result, one
    sentence each; ``extra``: figures of one build only."""

    backend: str
    device: str
    voxel_size: float
    block_size: int
    slices: int
    settings: RasterSettings
    slices_rasterized: int | None = None
    blocks_allocated: int = 0
    blocks_kept: int = 0
    fragments: int = 0
    fragments_composed: int = 0
    fragments_lost: int = 0
    pixels: int = 0
    fixed_point_bits: int = FIXED_POINT_BITS
    max_hits: int = 0
    correctly_rounded_division: bool | None = None
    times: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    @classmethod
    def of(cls, backend: str, device: str, spec, n_slices: int, settings: RasterSettings, **figures) -> "VoxelizeStats":
        """The stats of a voxelization of grid ``spec`` (voxel and block size) with ``figures`` added."""
        return cls(backend, device, spec.voxel_size, spec.block_size, n_slices, settings).add(figures)

    def add(self, figures: Mapping) -> "VoxelizeStats":
        """Take ``figures`` (meta keys as in the module docstring): fields are set, ``time_<stage>``
        goes to ``times``, anything else to ``extra``; returns self."""
        for key, value in figures.items():
            if key in _FIELDS:
                setattr(self, key, value)
            elif key.startswith("time_"):
                self.times[key[5:]] = value
            else:
                self.extra[key] = value
        return self

    @property
    def fixed_point_headroom(self) -> int:
        """Fragments a voxel may receive at ``fixed_point_bits`` (:func:`clvox.types.raster.fixed_point_headroom`)."""
        return fixed_point_headroom(self.fixed_point_bits)

    def _items(self) -> dict:
        out = {name: getattr(self, name) for name in _FIELDS if getattr(self, name) is not None}
        out.update(self.settings.as_meta())
        out["fixed_point_headroom"] = self.fixed_point_headroom
        out.update({f"time_{k}": v for k, v in self.times.items()})
        if self.notes:
            out["notes"] = list(self.notes)
        out.update(self.extra)
        return out

    def __getitem__(self, key: str):
        return self._items()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items())

    def __len__(self) -> int:
        return len(self._items())


_FIELDS = tuple(f.name for f in fields(VoxelizeStats) if f.name not in ("settings", "times", "notes", "extra"))
