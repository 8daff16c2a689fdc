# One section per stage; every key is a field of that stage's params dataclass (see its
# docstring). Unknown keys are errors. Override on the command line with --set STAGE.KEY=VALUE.
# Generated with the defaults by `python -m pipeline params > params.yaml`.
prepare:
  resolution: 512
  projection: orthographic
  margin: 0.05
  fov_deg: 30.0
body:
  min_height_px: 64
  seen_visibility: 0.5
  mask_threshold: 0.5
  detect_confidence: 0.5
  max_people: 3
  missing: fit
  iters_global: 60
  iters_pose: 140
  iters_shape: 80
  lr: 0.03
  w_keypoints: 1.0
  w_world: 0.0
  w_inside: 1.0
  w_coverage: 0.0
  w_pose_prior: 0.05
  w_joint_limits: 5.0
  w_shape_prior: 0.02
  w_depth: 0.05
  w_upright: 1.0
  robust_sigma: 0.01
  w_skin: 0.1
  coverage_trunc: 0.03
  min_visibility: 0.3
  silhouette_vertices: 1500
  coverage_pixels: 800
  calibrate: 1.0
  leg_starts: 0.0
normals:
  source: network
  resolution: 512
  checkpoint: ''
  network_size: 0
  smooth_normals: true
  mirror: true
depth:
  k: 2.0
  max_iter: 100
  tol: 0.0001
  solver: amg
  rtol: 0.001
  prior_weight: 0.0
  band_weight: 0.001
  band_base: 0.05
  band_loose: 3.0
  band_radius: 0.3
  band_tol: 0.01
  rim_weight: 1.0
  rim_nz: 0.5
  rim_huber: 3.0
  trust_rendered: true
  nonpositive: clamp
  clamp_nz: 0.1
  perspective: bini
  coarse_to_fine: 0
  rim_tol: 0.05
stitch:
  align: contour
  anchor: fit
  region_slope: 2.0
  region_min_pixels: 50
  fit_prior: 0.1
  fit_contact: 1.0
  fit_contact_noprior: 3.0
  fit_center: box
  fitted_prior_depth: mean
  fit_layered_gap: 0.05
  fit_layered_rim: 0.03
  fit_layered_tight: 0.04
  fit_layered_cloth: 0.01
  fit_rim_slope: 0.5
  discontinuity: jump
  jump: 10.0
  weight_tau: 0.1
  min_faces: 20
  preview: true
interpolate:
  ratio: 1.0
  max_rows: 256
  tear: 2.0
  min_faces: 20
  min_gap: 0.05
  rim: 0.45
  pinch_shift: 0.2
  tent: 0.2
  fill_holes: 4
  cut_handles: true
  self_intersections: true
  preview: true
complete:
  variants:
  - ours
  - linear
  - direct
  - poisson
  k: 1000
  mode: fast
  band: 200
  fast_rel_width: 0.25
  fast_damping: lanczos
  factor: auto
  rows: p
  bulge_threshold: 0.5
  bulge_fix: plane
  bulge_cap: 1.0
  poisson_depth: 9
  poisson_trim: 0.0
  poisson_scale: 1.5
  edit_tears: false
  untangle: true
  carve: false
  carve_margin: 0.015
  carve_topology: keep
  self_intersections: true
  preview: true
evaluate:
  n_samples: 1000
  seed: 0
  image_size: 512
  variants:
  - ours
  - linear
  - direct
  - poisson
  registration: none
  icp_iterations: 30
  pictures: true
  error_max_cm: 5.0
  dense: false
