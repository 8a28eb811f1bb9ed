"""Preload design maps (docs/maps.md): the separation threshold over a drive grid.

spec (MAP.toml), grid (chunks), sampling (the stage and its Monte-Carlo draws), points (one
point's threshold, one chunk's), engine (serial / process pool / Dask), store (the Zarr v3
store, written chunk by chunk), lookup (reading a map back), plot (`stagelab map --plot`);
advise and torque are the preload advisor built on lookup (docs/advisor.md).
"""
