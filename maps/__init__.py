"""The canonical maps (YAML shapes, PNG rasters and their sidecars). Installed as the package data
``planner.canonical_maps`` (pyproject.toml maps that name onto this folder), so `planner bench` and
`planner sweep` find them by name in a wheel too (planner.catalogue.maps_dir)."""
