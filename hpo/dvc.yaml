# The multi-objective search (paper 4.1-4.2, 5.1), kept out of the default pipeline: hpo/ is a
# DVC project of its own (hpo/.dvc, `dvc init --subdir`), which the project at the repository
# root does not collect, so its `dvc status`, `dvc metrics show` and `dvc plots show` say
# nothing about a search that never ran. Run it with
#   dvc --cd hpo repro              (or: python -m pipeline.hpo [--storage URL] ...)
# Extra workers on other machines: python -m pipeline.hpo --storage postgresql://... --search-only
# The stage runs at the repository root (wdir: ..), where its paths are spelled. Its outputs are
# uncached: DVC 3 caches no output outside its project.
# The study itself (hpo/optuna.db) and trial work folders (hpo/work/) persist between runs and
# are not DVC outputs, so an interrupted search continues where it stopped.
stages:
  hpo:
    wdir: ..
    cmd: python -m pipeline.hpo
    deps:
      - floodrl/__init__.py
      - floodrl/cli.py
      - floodrl/config.py
      - floodrl/experiment/__init__.py
      - floodrl/experiment/augment.py
      - floodrl/experiment/callbacks.py
      - floodrl/experiment/figures_style.py
      - floodrl/experiment/hpo.py
      - floodrl/experiment/hpo_figure.py
      - floodrl/experiment/hpo_objective.py
      - floodrl/experiment/hpo_report.py
      - floodrl/experiment/hpo_select.py
      - floodrl/experiment/hpo_space.py
      - floodrl/experiment/hpo_study.py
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
      - pipeline/hpo.py
      - data/tiles/train.zarr
      - data/tiles/val.zarr
      - data/tiles/test.zarr
    params:
      - hpo
      - profile
      - profiles
      - fleet
      - sensor
      - observation
      - reward
      - spawn
      - policy
      - ppo
      - train
      - evaluate
      - figures.dpi
    outs:
      - reports/hpo/trials.csv:
          cache: false
      - reports/hpo/candidates_episodes.csv:
          cache: false
      - reports/hpo/mlflow.json:
          cache: false
      - models/hpo_agent.zip:
          cache: false
      # Plain outs, not metrics/plots: DVC reads every dvc.yaml of the repository, so on a clone
      # where the search never ran, declared metrics/plots made every `dvc metrics show` and
      # `dvc plots show` warn "failed to load". The selection and front are in the HPO report.
      - reports/hpo/selection.json:
          cache: false
      - reports/hpo/pareto_front.csv:
          cache: false
      - reports/hpo/fig4_candidates.png:
          cache: false
