"""Exports of a voxel grid for path tracers: Mitsuba 3 (``.vol`` + ``scene.xml``), the paper's
compact offline format and Mitsuba 0.6's hierarchical grid. ``docs/formats.md`` documents every
file byte for byte.

``mitsuba(grid, out_dir, ...)`` writes them (see :mod:`clvox.export.mitsuba3`); ``read_vol`` and
``read_compact`` read the files back. A filesystem fault while an output directory is written
raises :class:`OutputError` (:mod:`clvox.export.outdir`).
"""
from .compact import read_compact
from .mitsuba3 import ExportResult, mitsuba
from .outdir import OutputError
from .vol import read_vol

__all__ = ["ExportResult", "OutputError", "mitsuba", "read_compact", "read_vol"]
