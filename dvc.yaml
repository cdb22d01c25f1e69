# The study as a DVC pipeline. Run `make repro` (or, with .venv active, `dvc repro`).
# Each stage lists its own code and exactly the params it reads, so `dvc exp run -S key=value`
# re-runs only what depends on the change.
stages:
  fetch:
    cmd: python -m pipeline.fetch
    deps:
      - pipeline/fetch.py
      - floodrl/geo/scenario.py
      - floodrl/geo/synthetic.py
      - floodrl/geo/ahr2021.py
      - floodrl/geo/download.py
    params:
      - data
    outs:
      - data/raw/current
  vectors:
    cmd: python -m pipeline.vectors
    deps:
      - pipeline/vectors.py
      - floodrl/geo/sources.py
      - floodrl/geo/fusion.py
      - floodrl/geo/build.py
      - data/raw/current
    params:
      - grid.crs
      - grid.resolution_m
      - fusion
    outs:
      - data/interim/vectors.gpkg
      - reports/fusion_metrics.json:
          cache: false
  tiles:
    cmd: python -m pipeline.tiles
    deps:
      - pipeline/tiles.py
      - floodrl/geo/raster.py
      - floodrl/geo/tiles.py
      - floodrl/geo/build.py
      - floodrl/geo/plots.py
      - floodrl/tile.py
      - data/raw/current
      - data/interim/vectors.gpkg
    params:
      - grid
      - tiles
    outs:
      - data/tiles/train.zarr
      - data/tiles/val.zarr
      - data/tiles/test.zarr
      - data/tiles/index.gpkg
      - reports/tiles_metrics.json:
          cache: false
      - reports/figures/fig1_tile.png:
          cache: false
metrics:
  - reports/fusion_metrics.json
  - reports/tiles_metrics.json
plots:
  - reports/figures/fig1_tile.png
