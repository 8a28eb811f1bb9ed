"""Preload design maps: the separation threshold over a drive grid, computed in parallel
(app.maps.engine), stored in Zarr (app.maps.store) and read back (app.maps.lookup). docs/maps.md."""
