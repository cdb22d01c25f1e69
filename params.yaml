# Every number the paper fixes is a default here (Thoma et al., sections 2-5).
# One section per concern; stages list the keys they read in dvc.yaml.
data:
  scenario: synthetic            # synthetic | ahr2021 | local
  seed: 2021
  synthetic:
    width_km: 8                  # AOI extent east-west (km)
    height_km: 6                 # AOI extent north-south (km)
    n_villages: 9
    n_farms: 40
    flood_height_m: 4.0          # water level above the river channel (m)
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
    ems: null                    # EMS directory or vector zip (GeoJSON or shapefile)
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
  important_min_damage_px: 2000  # damage pixels (2 m) for a tile to count as important
  split_seed: 7
  val:
    important: 3
    empty: 2
  test:
    important: 3
    empty: 2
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
sensor:
  footprint_m: 192.0
  fov_deg: 50.0
observation:
  crop_px: 96
  coverage_window_m: 500.0
reward:
  pixel: 0.0001
  flood: 0.02
  damaged: 0.05
  destroyed: 0.10
  survival: 0.01
  time: 0.005
  crash: 500.0
  completion: 50.0
  target_min_grade: 1            # damage grade counted as a target (1 possibly damaged .. 3 destroyed)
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
