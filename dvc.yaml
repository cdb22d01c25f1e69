# The study as a DVC pipeline. Run `make repro` (or, with .venv active, `dvc repro`).
# Each stage lists its own code and exactly the params it reads, so `dvc exp run -S key=value`
# re-runs only what depends on the change. A stage's deps list every module its command imports
# (tests/test_architecture.py checks it). The first stage, params, validates all of params.yaml and
# every other stage depends on its stamp: DVC deletes a stage's outputs before it runs it, so a bad
# value must stop the pipeline before any stage starts (pipeline/params.py).
stages:
  params:
    cmd: python -m pipeline.params
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/io.py
      - floodrl/paths.py
      - pipeline/params.py
    params:
      - params.yaml:
    outs:
      - data/params.ok
  fetch:
    cmd: python -m pipeline.fetch
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/geo/ahr2021.py
      - floodrl/geo/build.py
      - floodrl/geo/download.py
      - floodrl/geo/fusion.py
      - floodrl/geo/pipeline_stages.py
      - floodrl/geo/plots.py
      - floodrl/geo/raster.py
      - floodrl/geo/scenario.py
      - floodrl/geo/sources.py
      - floodrl/geo/synthetic/__init__.py
      - floodrl/geo/synthetic/flood.py
      - floodrl/geo/synthetic/geometry.py
      - floodrl/geo/synthetic/scene.py
      - floodrl/geo/synthetic/settlements.py
      - floodrl/geo/synthetic/style.py
      - floodrl/geo/synthetic/terrain.py
      - floodrl/geo/synthetic/writers.py
      - floodrl/geo/tiles.py
      - floodrl/io.py
      - floodrl/paths.py
      - floodrl/tile.py
      - pipeline/fetch.py
      - data/params.ok
    params:
      - data
    outs:
      - data/raw/current
  vectors:
    cmd: python -m pipeline.vectors
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/geo/ahr2021.py
      - floodrl/geo/build.py
      - floodrl/geo/download.py
      - floodrl/geo/fusion.py
      - floodrl/geo/pipeline_stages.py
      - floodrl/geo/plots.py
      - floodrl/geo/raster.py
      - floodrl/geo/scenario.py
      - floodrl/geo/sources.py
      - floodrl/geo/synthetic/__init__.py
      - floodrl/geo/synthetic/flood.py
      - floodrl/geo/synthetic/geometry.py
      - floodrl/geo/synthetic/scene.py
      - floodrl/geo/synthetic/settlements.py
      - floodrl/geo/synthetic/style.py
      - floodrl/geo/synthetic/terrain.py
      - floodrl/geo/synthetic/writers.py
      - floodrl/geo/tiles.py
      - floodrl/io.py
      - floodrl/paths.py
      - floodrl/tile.py
      - pipeline/vectors.py
      - data/params.ok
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
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/geo/ahr2021.py
      - floodrl/geo/build.py
      - floodrl/geo/download.py
      - floodrl/geo/fusion.py
      - floodrl/geo/pipeline_stages.py
      - floodrl/geo/plots.py
      - floodrl/geo/raster.py
      - floodrl/geo/scenario.py
      - floodrl/geo/sources.py
      - floodrl/geo/synthetic/__init__.py
      - floodrl/geo/synthetic/flood.py
      - floodrl/geo/synthetic/geometry.py
      - floodrl/geo/synthetic/scene.py
      - floodrl/geo/synthetic/settlements.py
      - floodrl/geo/synthetic/style.py
      - floodrl/geo/synthetic/terrain.py
      - floodrl/geo/synthetic/writers.py
      - floodrl/geo/tiles.py
      - floodrl/io.py
      - floodrl/paths.py
      - floodrl/tile.py
      - pipeline/tiles.py
      - data/params.ok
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
  train:
    cmd: python -m pipeline.train
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/experiment/__init__.py
      - floodrl/experiment/augment.py
      - floodrl/experiment/callbacks.py
      - floodrl/experiment/expert_iteration.py
      - floodrl/experiment/fleet_ppo.py
      - floodrl/experiment/group_relative.py
      - floodrl/experiment/imitation.py
      - floodrl/experiment/methods.py
      - floodrl/experiment/planner_hint.py
      - floodrl/experiment/prior_channels.py
      - floodrl/experiment/prior_model.py
      - floodrl/experiment/resume.py
      - floodrl/experiment/rollout.py
      - floodrl/experiment/served_agent.py
      - floodrl/experiment/stage_inputs.py
      - floodrl/experiment/stats.py
      - floodrl/experiment/tracking.py
      - floodrl/experiment/train.py
      - floodrl/experiment/validation.py
      - floodrl/geo/tiles.py
      - floodrl/io.py
      - floodrl/paths.py
      - floodrl/planners/__init__.py
      - floodrl/planners/base.py
      - floodrl/planners/fixed_pattern.py
      - floodrl/planners/flights.py
      - floodrl/planners/greedy.py
      - floodrl/planners/lawnmower.py
      - floodrl/planners/prior_lawnmower.py
      - floodrl/policy/__init__.py
      - floodrl/policy/extractors.py
      - floodrl/sim/__init__.py
      - floodrl/sim/env.py
      - floodrl/sim/fixtures.py
      - floodrl/sim/kernels.py
      - floodrl/sim/motion.py
      - floodrl/sim/planes.py
      - floodrl/sim/render.py
      - floodrl/sim/shield.py
      - floodrl/sim/spawn.py
      - floodrl/sim/threads.py
      - floodrl/sim/vec_env.py
      - floodrl/tile.py
      - pipeline/train.py
      - data/params.ok
      - data/tiles/train.zarr
      - data/tiles/val.zarr
    params:
      - data.scenario
      - grid.tile_size_m
      - grid.resolution_m
      - fleet
      - sensor
      - observation
      - reward
      - spawn
      - profile
      - profiles
      - policy
      - ppo
      - train
      - baselines.seed             # the prior (context channels) and the imitation teacher
      - baselines.prior
      - baselines.greedy
    outs:
      - models/agent.zip
      - models/clone.zip           # the policy at step 0 (the clone), flown as method "clone"
      - models/prior.skops         # the damage prior of the context channels (train tiles only)
      - models/checkpoints:
          persist: true            # a re-run after a kill resumes from here (fingerprinted)
      - reports/train/history.csv:
          cache: false
      - reports/train/metrics.json:
          cache: false
      - reports/mlflow/train.json:
          cache: false
  evaluate:
    cmd: python -m pipeline.evaluate
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/experiment/__init__.py
      - floodrl/experiment/baselines.py
      - floodrl/experiment/leaf_value.py
      - floodrl/experiment/decomposition.py
      - floodrl/experiment/evaluate.py
      - floodrl/experiment/headline.py
      - floodrl/experiment/methods.py
      - floodrl/experiment/planner_hint.py
      - floodrl/experiment/prior_channels.py
      - floodrl/experiment/prior_model.py
      - floodrl/experiment/replay.py
      - floodrl/experiment/rollout.py
      - floodrl/experiment/stage_inputs.py
      - floodrl/experiment/stats.py
      - floodrl/experiment/tracking.py
      - floodrl/geo/tiles.py
      - floodrl/io.py
      - floodrl/paths.py
      - floodrl/planners/__init__.py
      - floodrl/planners/base.py
      - floodrl/planners/fixed_pattern.py
      - floodrl/planners/flights.py
      - floodrl/planners/greedy.py
      - floodrl/planners/lawnmower.py
      - floodrl/planners/prior_lawnmower.py
      - floodrl/policy/__init__.py
      - floodrl/policy/extractors.py
      - floodrl/sim/__init__.py
      - floodrl/sim/env.py
      - floodrl/sim/fixtures.py
      - floodrl/sim/kernels.py
      - floodrl/sim/motion.py
      - floodrl/sim/planes.py
      - floodrl/sim/render.py
      - floodrl/sim/shield.py
      - floodrl/sim/spawn.py
      - floodrl/sim/threads.py
      - floodrl/tile.py
      - pipeline/evaluate.py
      - data/params.ok
      - models/agent.zip
      - models/clone.zip
      - models/prior.skops
      - data/tiles/train.zarr
      - data/tiles/val.zarr
      - data/tiles/test.zarr
      - data/tiles/index.gpkg
    params:
      - data.scenario
      - grid.tile_size_m
      - grid.resolution_m
      - fleet
      - sensor
      - observation
      - reward
      - spawn
      - evaluate
      - baselines
      - tiles.important_min_damage_px  # greedy_value: which training tiles hold damage
      - train.imitation
    outs:
      - models/baselines
      - reports/eval/episodes.csv:
          cache: false
      - reports/eval/curves.npz
      - reports/eval/discovery_curve.csv:
          cache: false
      - reports/metrics.json:
          cache: false
      - reports/headline.json:
          cache: false
      - reports/eval/paired.json:
          cache: false
      - reports/eval/decomposition.json:
          cache: false
      - reports/eval/decomposition.md:
          cache: false
      - reports/mlflow/evaluate.json:
          cache: false
  figures:
    cmd: python -m pipeline.figures
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/experiment/__init__.py
      - floodrl/experiment/baselines.py
      - floodrl/experiment/leaf_value.py
      - floodrl/experiment/decomposition.py
      - floodrl/experiment/evaluate.py
      - floodrl/experiment/figures.py
      - floodrl/experiment/figures_episode.py
      - floodrl/experiment/figures_style.py
      - floodrl/experiment/headline.py
      - floodrl/experiment/methods.py
      - floodrl/experiment/planner_hint.py
      - floodrl/experiment/prior_channels.py
      - floodrl/experiment/prior_model.py
      - floodrl/experiment/replay.py
      - floodrl/experiment/rollout.py
      - floodrl/experiment/stage_inputs.py
      - floodrl/experiment/stats.py
      - floodrl/experiment/tracking.py
      - floodrl/geo/tiles.py
      - floodrl/io.py
      - floodrl/paths.py
      - floodrl/planners/__init__.py
      - floodrl/planners/base.py
      - floodrl/planners/fixed_pattern.py
      - floodrl/planners/flights.py
      - floodrl/planners/greedy.py
      - floodrl/planners/lawnmower.py
      - floodrl/planners/prior_lawnmower.py
      - floodrl/policy/__init__.py
      - floodrl/policy/extractors.py
      - floodrl/sim/__init__.py
      - floodrl/sim/env.py
      - floodrl/sim/fixtures.py
      - floodrl/sim/kernels.py
      - floodrl/sim/motion.py
      - floodrl/sim/planes.py
      - floodrl/sim/render.py
      - floodrl/sim/shield.py
      - floodrl/sim/spawn.py
      - floodrl/sim/threads.py
      - floodrl/tile.py
      - pipeline/figures.py
      - data/params.ok
      - models/agent.zip
      - models/clone.zip
      - models/prior.skops
      - models/baselines
      - data/tiles/test.zarr
      - reports/eval/episodes.csv
      - reports/eval/discovery_curve.csv
      - reports/train/metrics.json
    params:
      - data.scenario
      - grid.tile_size_m
      - grid.resolution_m
      - fleet
      - sensor
      - observation
      - reward
      - spawn
      - evaluate
      - baselines
      - figures
    outs:
      - reports/figures/fig1_layers.png:
          cache: false
      - reports/figures/fig2_observation.png:
          cache: false
      - reports/figures/fig3_spawns.png:
          cache: false
      - reports/figures/fig4_discovery_vs_coverage.png:
          cache: false
      - reports/figures/fig5_time_to_discovery.png:
          cache: false
      - reports/figures/fig6_trajectories.png:
          cache: false
      - reports/figures/episode.gif:
          cache: false
      - reports/mlflow/figures.json:
          cache: false
# Only the headline (about 15 numbers, floodrl/experiment/headline.py) is a DVC metric, so
# `dvc metrics show/diff` and `dvc exp show` list results, not timings. The detail
# (reports/metrics.json, reports/eval/paired.json, the train/fusion/tiles reports with their
# seconds, wall_s and steps_per_s) are plain outputs of their stages.
metrics:
  - reports/headline.json
plots:
  - reports/figures/fig1_tile.png
  - Time to discovery (test tiles):
      template: linear
      x: t_s
      y:
        reports/eval/discovery_curve.csv: [agent, lawnmower]
      x_label: mission time (s)
      y_label: damage discovered (fraction)
  - Validation during training:
      template: linear
      x: step
      y:
        reports/train/history.csv: [discovery, coverage, crash_rate]
      x_label: training decisions (agent steps)
      y_label: validation score (fraction of episodes or area)
  - reports/figures/fig1_layers.png
  - reports/figures/fig2_observation.png
  - reports/figures/fig3_spawns.png
  - reports/figures/fig4_discovery_vs_coverage.png
  - reports/figures/fig5_time_to_discovery.png
  - reports/figures/fig6_trajectories.png
