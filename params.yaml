# Every number the paper fixes is a default here (Thoma et al., sections 2-5).
# One section per concern; stages list the keys they read in dvc.yaml.
# reward comes first: `dvc exp show` lists params in file order, right after the headline.
reward:                          # paper values in floodrl.config.Reward; tuned on the val tiles:
  pixel: 0.0015                  #   paper 1e-4 (the agent then gave up 8 points of coverage)
  flood: 0.002                   #   paper 0.02, 0.05, 0.10: the flood term outweighed damage
  damaged: 0.3                   #   90:1 on flooded tiles; 0.1 kept the clone (PPO lost discovery on val)
  destroyed: 0.45
  survival: 0.01
  time: 0.005
  crash: 500.0
  completion: 50.0
  target_min_grade: 1            # damage grade counted as a target (1 possibly damaged .. 3 destroyed)
data:
  scenario: synthetic            # synthetic | ahr2021 | local
  seed: 2021
  synthetic:
    width_km: 8                  # AOI extent east-west (km)
    height_km: 6                 # AOI extent north-south (km)
    n_villages: 9
    n_farms: 40
    flood_height_m: 3.0          # water level above the river channel (m)
    world:                       # many scenes in one AOI (n_scenes > 1; the 5 keys above then unused)
      n_scenes: 1                # 1 = the single valley above; > 1 = scenes of scene_km x scene_km
                                 #   on a grid, each its own valley, towns, farms, roads, flood, damage
      scene_km: 4                # whole km, so scene edges are tile edges
      columns: 0                 # scenes per row (0 = ceil(sqrt(n_scenes)))
      villages_per_km2: 0.45     # per scene: Poisson means
      farms_per_km2: 4.0
      flood_height_min_m: 2.0    # per scene: water level drawn uniformly in [min, max] (m)
      flood_height_max_m: 5.0
      dry_scenes: 0.1            # share of scenes without flood or damage
      # Study scale (>= 300 damaged train tiles; 10 val, 25 test tiles with damage), 960 km²:
      #   dvc exp run -S data.synthetic.world.n_scenes=60 -S data.synthetic.world.columns=10
      #     -S tiles.val.important=10 -S tiles.val.empty=4
      #     -S tiles.test.important=25 -S tiles.test.empty=10
    realism:                     # as uncertain as a real event (calibrated on ../shared/data statistics)
      dem_res_m: 90.0            # the DEM seen: true terrain averaged over 90 m cells (SRTM-like) ...
      dem_noise_m: 4.0           # ... with this error per cell (m); the flood uses the true terrain
      dem_void_share: 0.25       # no DEM along the west or east edge, this share of the width
      building_block_km: 1       # OSM building layer drawn per 1 km block: complete, partial, none
      buildings_complete: 0.3
      buildings_partial: 0.3     # holds partial_keep of the buildings; the rest of the blocks none
      partial_keep: 0.5
      damage_field_m: 45.0       # hidden correlated damage field (debris, flow paths): wavelength
      damage_field_sd: 2.5       #   and sd in logits; fitted to the real 50-100 m clustering
      velocity_w: 0.5            # damage grade from depth x velocity proxy (0 = depth alone)
  ahr2021:
    products:                    # EMS vector packages; add AOIs here
      - name: EMSR517_AOI15_GRA_PRODUCT_r1_RTP01_v1
        url: https://cems-mapping-website.s3.eu-west-1.amazonaws.com/static/activations/EMSR517/EMSR517_AOI15_GRA_PRODUCT_r1_RTP01_v1_vector.zip
        sha256: null             # pin once known; null = trust on first use, recorded in data/raw/checksums.json
        member_sha256:
          EMSR517_AOI15_GRA_PRODUCT_observedEventA_r1_v1.json: 075015107cc469578ee0c91a70703d3656d304b768e459ccb68dbfd79b858f1f
    dem_url_template: https://copernicus-dem-30m.s3.amazonaws.com/Copernicus_DSM_COG_10_{lat}_00_{lon}_00_DEM/Copernicus_DSM_COG_10_{lat}_00_{lon}_00_DEM.tif
    overpass_date: "2021-07-01T00:00:00Z"
    retries: 5
    backoff_s: 1.0
    timeout_s: 60
  local:
    ems: null                    # EMS directory or vector zip (GeoJSON or shapefile), or a list of them
    osm: null                    # optional: .osm, .osm.pbf, .gpkg or .geojson
    dem: null                    # optional: GeoTIFF or SRTM .hgt
grid:
  crs: EPSG:25832
  resolution_m: 2.0
  tile_size_m: 1000.0
fusion:
  max_distance_m: 15.0           # nearest building accepted for a point outside every footprint
  fallback_size_m: 12.0          # square footprint for unmatched points
tiles:
  min_aoi_fraction: 0.25
  min_osm_coverage: 0.0          # keep tiles with this fraction inside the OSM extent (0 = all)
  important_min_damage_px: 1000  # damage pixels (2 m, i.e. 4,000 m² of footprint) for "important"
  split_seed: 7
  split: stratified              # stratified (val/test drawn below) | all_test (every kept tile tests)
  test_products: []              # EMS products held out whole as the test split (tile index `product`)
  val:
    important: 2
    empty: 2
  test:
    important: 3
    empty: 3
  figure_tile: null              # tile id for the Fig. 1 panel; null = the most damaged tile
fleet:
  n_drones: 3
  speed_mps: 25.0
  altitude_m: 200.0
  yaw_rate_dps: 15.0
  dt_s: 0.2
  action_repeat: 4
  horizon_s: 45.0
  min_separation_m: 50.0
  safety_shield: true            # not in the paper: every method's joint action passes a crash-free-escape shield
  shield_horizon_decisions: 2
sensor:
  footprint_m: 192.0
  fov_deg: 50.0
observation:
  crop_px: 96
  coverage_window_m: 500.0
  layer_window_m: 800.0          # not in the paper (null = the 192 m camera footprint): DEM, OSM and
                                 #   flood extent over 800 m, damage grades only inside the footprint
  context_window_m: 2400.0       # not in the paper (null = none): 2 more channels per drone, the
                                 #   damage prior (fitted on the train tiles) and coverage over 2.4 km
  revealed_damage: false         # not in the paper: the flood/damage channel also shows the damage
                                 #   grades of cells already covered (a memory of what the sensor saw)
spawn:
  train: uniform_sector
  test: gaussian_formation
  formation_spacing_m: 250.0
  sigma_lateral_m: 25.0
  sigma_longitudinal_m: 25.0
  edge_margin_m: 100.0           # uniform_sector: along-edge positions U[margin, L - margin]
  formation_depth_m: 100.0       # gaussian_formation: ideal points this far inside the entry edge
  formation_edge: random         # random | north | east | south | west
  sector_depth_m: 0.0            # uniform_sector: start this far inside the edge (0 = on it)
  min_spawn_separation_m: 100.0  # redraw a spawn with any pair closer than this
# --- learning (train → evaluate → figures) ----------------------------------------------------
profile: quick                   # quick (CPU, the default) | paper (paper network, >= 1e6 steps, GPU)
profiles:                        # what a profile sets on top of policy/ppo/train/evaluate/figures
  quick: {}                      # the sections below, as written
  paper:
    policy: {arch: paper}
    train: {total_timesteps: 2000000, n_envs: 32, torch_threads: 0, eval_every_steps: 100000,
            checkpoint_every_steps: 50000}
    ppo: {n_steps: 128, batch_size: 512, n_epochs: 4}
policy:
  arch: fast                     # paper (late fusion on 96x96, sec. 3.5) | fast (same on 32x32)
  hint_logit: 0.0                # > 0: residual policy over the greedy planner's advice (logit bonus)
ppo:                             # stable_baselines3.PPO arguments (tuned on the val tiles)
  learning_rate: 0.00015         # low: PPO fine-tunes the cloned planner (5e-4 undid the clone)
  lr_schedule: linear            # constant | linear (learning_rate -> 0 at the last step)
  n_steps: 64                    # decisions per env per rollout
  batch_size: 256
  n_epochs: 3
  gamma: 0.97                    # per decision (0.8 s)
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.002
  vf_coef: 0.5
  max_grad_norm: 0.5
  target_kl: null
  normalize_reward: true         # VecNormalize(norm_obs=False): rewards scaled by the return's std
train:
  total_timesteps: 40960         # PPO decisions after the cloning, summed over envs (~5 min on 2 cores)
  n_envs: 16                     # envs stepped in one process (BatchedFleetVecEnv)
  damaged_tile_repeat: 4         # tiles with targets drawn 4x as often (most tiles are empty)
  augment: dihedral              # dihedral (8 rotations/reflections of every train tile) | none
  val_augment: true              # validate on the 8 variants of each val tile (test: never)
  seed: 0
  shield: none                   # shield in training: none | policy (flown = learned) | env
  imitation: greedy              # clone the greedy planner before PPO (not in the paper) | none
  imitation_episodes: 120        # teacher episodes on the training tiles (training spawn)
  imitation_epochs: 12           # per fit; val discovery rose with epochs (16 vs 8) and rounds
  imitation_lr: 0.001
  dagger_rounds: 2               # DAgger: the clone flies, the planner labels, clone again
  dagger_episodes: 80            # clone episodes per DAgger round
  dagger_epochs: 4               # passes after each round, on from the clone (null = imitation_epochs)
  exit_iterations: 0             # expert iteration after the clone: best of the teacher and
  exit_starts: 96                #   exit_samples sampled flights of the policy from each of
  exit_samples: 6                #   exit_starts training starts, distilled (exit_epochs passes
  exit_epochs: 3                 #   at exit_lr); each round validated (0 = none)
  exit_lr: 0.0003
  grpo_iterations: 0             # group-relative updates after the clone: grpo_samples sampled
  grpo_starts: 32                #   flights (shield on) and one argmax flight from each of
  grpo_samples: 8                #   grpo_starts training starts; advantage = return standardised
  grpo_epochs: 3                 #   in its group; clipped surrogate + grpo_kl * KL(clone || policy)
  grpo_lr: 0.0001                #   at grpo_lr; each iteration validated (0 = none)
  grpo_kl: 0.05
  critic_blocks: 0               # > 0: a privileged critic (training only) that also reads the time left
                                 #   and a B x B map of coverage and undiscovered targets; 0 = SB3's
  torch_threads: 0               # 0 = one per core (OpenMP waits passively, see floodrl.experiment)
  tile_cache: 64                 # training tiles held in memory at once (~5 MB each), read from the store as drawn
  device: auto                   # auto (CUDA when present) | cpu | cuda
  eval_every_steps: 20480        # validation on the val tiles (test spawn); best model kept
  eval_seeds: 2                  # episodes per val tile (and variant) per validation
  max_crash_rate: 0.05           # a validation above this crash rate is not "best" if any is below
  max_coverage_deficit: 0.02     # ...nor one covering > 2 points less than the Lawnmower on val
  min_val_gain: 0.01             # a later validation replaces the kept model only if it finds 1 point
                                 #   more (or, below the coverage floor, covers 1 point more)
  checkpoint_every_steps: 20000  # resumable checkpoints in models/checkpoints (persisted)
  progress_bar: true
evaluate:
  n_seeds: 20                    # episodes per test tile and method (paper 5.2)
  seed: 100000                   # episode k of every tile uses seed + k, for every method
  deterministic: true
  confidence: 0.95
figures:
  tile: null                     # test tile of Fig. 2/6 and the GIF; null = most damaged
  seed: 0                        # evaluation episode (evaluate.seed + this) shown in Fig. 2/6, GIF
  n_spawn_samples: 40            # episodes per spawn strategy in Fig. 3
  gif_fps: 12
  gif_every: 1                   # a GIF frame every this many decisions
  dpi: 110
hpo:                             # multi-objective search (paper 4.1-4.2, 5.1): `dvc --cd hpo repro`
  study: floodrl-moo             # Optuna study name; a new search configuration needs a new name
  storage: null                  # null = sqlite:///hpo/optuna.db; postgresql://... lets workers join
  n_trials: 20                   # completed trials the study should hold (all workers together)
  timesteps: 50000               # training decisions per trial (about 3 min with policy.arch fast)
  eval_every_steps: 20000        # validation within a trial (val tiles, test spawn); best kept
  eval_seeds: 2                  # episodes per val tile per validation of a trial
  seed: 0                        # TPE sampler seed
  n_startup_trials: 8            # random trials before TPE models the front
  candidates: 3                  # Pareto-front trials retrained with fresh seeds and tested (Fig. 4)
  retrain_seed: 1000             # candidate k trains with seed retrain_seed + k
  retrain_timesteps: 120000      # null = train.total_timesteps
  imitation: none                # trials from scratch (the paper's search) | greedy (+3 min a trial)
  heartbeat_interval_s: 60       # running trials record a heartbeat this often
  grace_period_s: 180            # no heartbeat for this long: the trial is failed and retried
  max_retry: 2                   # retries of a trial whose worker died
  space:                         # Table 1; low/high inclusive, log or step sampling, or a fixed value
    ppo:
      learning_rate: {low: 1.0e-5, high: 5.0e-4, log: true}
      ent_coef: {low: 1.0e-6, high: 0.02, log: true}
    reward:
      pixel: {low: 1.0e-5, high: 5.0e-4, log: true}
      flood: {low: 0.005, high: 0.10, step: 0.005}
      damaged: {low: 0.01, high: 0.20, step: 0.005}
      destroyed: {low: 0.005, high: 0.20, step: 0.005, above: damaged}  # damaged + increment
      survival: {low: 0.0, high: 0.10, step: 0.005}
      crash: {low: 50.0, high: 500.0, step: 25.0}
      time: {low: 0.001, high: 0.02, log: true}
      completion: {value: 50.0}
  order: [flood, damaged, destroyed]  # strictly increasing; violating samples rejected untrained
baselines:                       # baselines that know what the agent knows (fitted on train tiles)
  methods: [fixed_pattern, prior_lawnmower, greedy_planner]
  seed: 0                        # prior sampling and the fixed-pattern search
  prior:                         # per-pixel damage probability from the static layers
    model: hgb                   # hgb (HistGradientBoosting) | logistic
    samples_per_stratum: 1500    # pixels drawn per (tile, infra class, damaged?) stratum, weighted back
    max_samples: 2000000         # at most this many in all (fewer per stratum above 83 tiles)
    density_radii_m: [50.0, 150.0]  # building-density windows (half-side, m)
    calibration: isotonic        # isotonic (out-of-fold, folds by tile) | none
    max_iter: 80
    cap_distance_m: 1000.0
    unknown_copies: true         # also fit each tile as if its building layer were unknown (no OSM)
  fixed_pattern:                 # best open-loop plan on the training tiles (cross-entropy search)
    iterations: 40
    population: 96
    elite_frac: 0.1
    smoothing: 0.7
    noise_samples: 8             # noisy test spawns every schedule must survive
    library_size: 8              # best schedules kept; the first safe from the actual spawn is flown
    border_margin_m: 5.0
    separation_margin_m: 5.0
    coverage_weight: 0.05        # coverage fraction added to the mean discovery
    search_res_m: 8.0            # grid the search scores coverage on (physics exact regardless)
    layout_offsets: 5            # Lawnmower layouts scored first (seed + fallback); 0 = skip
  prior_lawnmower:               # Lawnmower lanes fitted per tile to the prior map
    offsets: 7                   # lane offsets tried per orientation, spread over one footprint
    border_margin_m: 5.0
    separation_margin_m: 5.0
    max_coverage_loss: 0.03      # at most this much less coverage than the plain Lawnmower
  greedy:                        # receding-horizon search on the prior map
    depth: 4                     # decisions searched ahead (chosen on the validation tiles)
    beam: 8                      # sequences kept per drone for the joint search
    plan_res_m: 8.0
    coverage_weight: 0.01        # value of a newly covered 2 m pixel, in expected damaged pixels
    lookahead_m: 200.0
    lookahead_weight: 0.25
    update_radius_m: 50.0        # revealed damage rescales the prior within this window
    update_strength: 4.0         # pseudo-count damping that rescaling
    escape_straight_m: 200.0
    border_margin_m: 5.0
    separation_margin_m: 10.0
  greedy_value:                  # greedy_value: the greedy search + a leaf value chosen by training
                                 #   returns (add greedy_value to methods; ~6 min on 2 cores)
    scales: [1.0, 3.0, 6.0]      # candidates: scale x ring weights x sector profile, and w = 0;
    rings: [1.0, 1.0, 1.0, 1.0]  #   value-map mass of the drone's own cells 0-150-300-500-800 m
    sectors: [[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]]  # (ahead, side, behind) weights per profile
    tiles: 24                    # successive halving: per round, fresh training tiles with damage,
    other_tiles: 8               #   without, and episodes per tile (test spawn); the better
    seeds: 2                     #   half is kept until one candidate is left
    seed: 0
    prior_holdout: 0.0           # > 0: rank on this share of the training tiles, flown on a prior
                                 #   refitted on the rest (unseen tiles, as on test)
