# msn-backend default configuration. Every key is optional; an unknown key is an error.
# Thresholds from the MSN-SLAM paper (section IV-A): tau_co, tau_flow, n_local, delta_dist, delta_vis.

# Factor graph and iSAM2.
graph:
  # Incremental solver parameters.
  isam2:
    # iSAM2 relinearization threshold on the tangent delta (GTSAM default).
    relinearize_threshold: 0.1
    # Check relinearization every this many updates (GTSAM default).
    relinearize_skip: 10
    # Linear solver inside iSAM2: CHOLESKY or QR.
    factorization: CHOLESKY
    # Back-substitution stops below this change (GTSAM default).
    wildfire_threshold: 0.001
    # Rebuild with a fresh ordering once updates re-eliminated this many times the graph's keys more than just after the last rebuild; 0 never.
    reorder_factor: 20.0
  # Sigma (rad) of the prior that fixes the first pose of the first robot.
  prior_sigma_rot: 1.0e-06
  # Sigma (m) of the prior that fixes the first pose of the first robot.
  prior_sigma_trans: 1.0e-06
  # Sigma (rad, m) of the prior fixing a later robot's first pose until loops join it to the map (removed
  # then). Loose, it makes iSAM2's Cholesky fail: at 1.0, 8 robots of 800 poses had 44 indeterminant systems.
  other_robot_prior_sigma: 0.001
  # Robust kernel on loop-closure factors.
  loop_kernel: huber
  # Kernel parameter (Huber/Cauchy k, DCS phi), whitened units; it bounds the norm of the whole 6-DoF error, so 4.1 = sqrt(chi2_6 at 0.99) leaves ~99% of calibrated true loops at full weight.
  loop_kernel_param: 4.1
  # Sigma of the damping prior added near a key after an indeterminant system.
  damping_sigma: 1000.0
  # A key counts as changed (and is published) when it moved more than this.
  change_tolerance: 1.0e-06
  # 2D pose graphs lifted to 3D: out-of-plane sigmas relative to each edge's in-plane ones (roll, pitch: its heading sigma; z: its smaller position sigma). They change no planar estimate, only the conditioning.
  planar_lift_scale: 1.0
# Local-to-global batch refinement.
refinement:
  # Run batch refinement of the whole graph in a worker process.
  enabled: true
  # Background refinements: LM from the current estimate, chordal, a spanning tree, the front-ends' guesses,
  # or best (all of them, the lowest error wins).
  initialization: estimate
  # The refinement at shutdown: the same choice (one start can end in a local minimum).
  final_initialization: best
  # A background refinement after at least this many new loops tries every start (best); 0 never.
  large_loop_event: 50
  # Seconds for the starts after the estimate's, together; a start cut at it keeps what it reached.
  starts_budget_s: 120.0
  # Levenberg-Marquardt iteration limit.
  max_iterations: 100
  # Levenberg-Marquardt relative error tolerance.
  relative_error_tol: 1.0e-07
  # At most one refinement is started per this many seconds...
  min_interval_s: 2.0
  # ... or per this many graph updates, whichever comes first (both back off alike): a replay faster than real
  # time gets its checks as a robot does, per measurement; 0: seconds only.
  min_interval_updates: 100
  # A refinement that improves nothing multiplies the wait before the next by this (one applied resets it).
  backoff: 2.0
  # Upper bound of the backed-off wait between background refinements.
  max_interval_s: 60.0
  # Loop closures that must arrive before another refinement is triggered.
  min_new_loops: 1
  # Apply a background refinement only if it lowers the error this much (relative); the final one if lower.
  min_improvement: 0.0001
  # Run a final refinement when the session closes.
  on_shutdown: true
  # Niceness the worker process adds to its own (Unix nice, 0-19): on a busy machine its batch work yields the CPU to the graph node's intake, updates and acks; on an idle one it runs at full speed.
  worker_nice: 10
# Journal, snapshots and session directory.
storage:
  # When the journal is fsynced: always, commit or never.
  fsync: commit
  # Group commit: at most one journal fsync per this interval; acks wait for it (commit policy).
  fsync_interval_ms: 10.0
  # Write a snapshot (records + estimate) every this many updates.
  snapshot_every_updates: 500
  # How many snapshots to keep in the session directory.
  snapshots_kept: 2
  # Inbound payloads larger than this are rejected.
  max_message_bytes: 67108864
# Loop closure: place recognition, verification, outlier rejection.
loops:
  # Cosine similarity a place-recognition candidate needs (paper: tau_co).
  tau_co: 0.75
  # Candidates taken from the descriptor index per keyframe.
  top_k: 5
  # Most recent own keyframes excluded from place recognition.
  temporal_gap: 30
  # Opt-in: front-ends' RelativePose loops skip every layer (robust kernel only); by default all are gated.
  trust_frontend_loops: false
  # Lowe ratio test on local descriptor matches (best / second best distance).
  match_ratio: 0.8
  # Putative descriptor matches needed before RANSAC runs.
  min_matches: 12
  # RANSAC hypotheses per candidate (3D-3D and PnP).
  ransac_iterations: 300
  # 3D-3D inlier distance at zero range (m); grows with ransac_inlier_rel.
  ransac_inlier_m: 0.3
  # 3D-3D inlier distance added per metre of point range.
  ransac_inlier_rel: 0.02
  # PnP inlier reprojection error (px).
  pnp_inlier_px: 3.0
  # Inliers a verified loop needs.
  min_inliers: 15
  # Inliers / putative matches a verified loop needs.
  min_inlier_ratio: 0.3
  # Gate each loop against the current estimate and its marginal covariance.
  mahalanobis: true
  # Chi-square (6 DoF) quantile of the Mahalanobis gate.
  mahalanobis_p: 0.999
  # Loops spanning more keyframes of one chain skip the joint-marginal gate (costly there) for PCM and the consistency check, unless the chain's own uncertainty already refuses them; 0: never skip.
  joint_gate_max_span: 200
  # Scale the loop layers' thresholds (and the loop kernel) up when the loops' errors are clearly larger than their covariances say, by the loops' a-posteriori variance factor (gates.variance_factor).
  noise_scale: true
  # Pairwise consistency (PCM): accept loops only in a mutually consistent group.
  pcm: true
  # Chi-square (6 DoF) quantile of the pairwise consistency test.
  pcm_p: 0.99
  # Mutually consistent loops needed before a group is accepted.
  pcm_min_group: 3
  # Keyframes along either trajectory within which two loops are compared.
  pcm_window: 20
  # Accepted loops nearest to a new one that vote on it (PCM), at most.
  pcm_max_votes: 5
  # After an update, remove the newest loops if the graph cannot agree with them.
  post_check: true
  # Mean chi-square (6 DoF) residual of the newest loops after the update above which they are removed.
  post_check_chi2: 100.0
  # Extra Gauss-Newton steps (forced relinearization) the graph gets to agree before loops are removed.
  post_check_iterations: 3
  # Refinements weigh every measured loop against all others (robust solve): they retract and reinstate loops.
  consistency: true
  # DCS phi (whitened units) of the consistency check's robust solve.
  consistency_phi: 1.0
  # Consistency check: a loop disagrees beyond this many times the 90th percentile of the plausible loops' residual d2 (as well as beyond the gate's quantile); 0 turns it off.
  consistency_fence: 50.0
  # Seconds a consistency check may take; the starts it has not reached by then are skipped (reported).
  consistency_budget_s: 120.0
# Front-end tracking thresholds.
tracking:
  # Mean optical flow (px) that makes a new keyframe (paper: tau_flow).
  tau_flow: 2.5
  # Keyframes in the tracker's local window (paper: N_local).
  n_local: 15
# Neural submaps: allocation, fields, training, memory, distillation.
submaps:
  # Tri-plane field and decoder of every submap.
  field:
    # Plane size N of the tri-plane (three N x N planes).
    resolution: 128
    # Feature channels C per plane.
    channels: 16
    # Width of the decoder MLP's hidden layers.
    hidden: 32
    # Hidden layers of the decoder MLP.
    layers: 2
    # Positional-encoding octaves of the contracted point.
    frequencies: 4
    # Share of each plane's width that the submap's bounds get; contraction maps the rest of space to the rim.
    inner_fraction: 0.8
    # Rows of the submap's background colour map over ray directions (what rays that hit nothing see); 0: none.
    background_height: 256
  # Torch device the mapping node trains and renders on: cpu, cuda, cuda:N or auto.
  device: cpu
  # Camera distance (m) from the active submap's centre that opens a new submap.
  delta_dist: 2.0
  # Visible share of the active submap's keyframes below which a new one opens.
  delta_vis: 0.6
  # Sigma (rad and m) of the tight factor tying a submap anchor to its keyframe.
  anchor_sigma: 0.001
  # Half size of a submap's bounds, centred this far in front of its anchor camera.
  half_extent_m: 2.0
  # The mapping node resamples keyframes wider than this for training (0 keeps what was sent).
  image_width: 320
  # Rays per training step.
  rays: 1024
  # Share of each step's rays for keyframes behind their fair share so far (late arrivals); rest uniform.
  catch_up_share: 0.25
  # Samples per training ray (and per ray of the fine rendering pass).
  samples: 32
  # Samples of the coarse rendering pass that finds the surface.
  render_samples: 32
  # Half of the samples fall within this relative band around the measured depth.
  depth_band: 0.1
  # Nearest sample distance along a ray (m).
  near_m: 0.1
  # Farthest stratified sample (m); indoor default, on the living room 8 m cost 5 dB at equal budget.
  far_m: 4.0
  # Adam learning rate of the planes (1e-2 was 0.2 dB worse on the living room).
  lr: 0.003
  # Adam learning rate of the decoder MLP and the background map.
  mlp_lr: 0.01
  # Weight of the metric depth L1 against the photometric L2 (1.0 starved the colour: 0.5 dB less).
  depth_weight: 0.1
  # Weight of the loss that empties space in front of the measured surface.
  free_space_weight: 1.0
  # Pixels without sensor depth count as beyond range: their rays are emptied onto the background.
  empty_without_depth: false
  # Frozen submaps' fields kept in memory; beyond it the least recently used go to disk.
  max_resident_mb: 128.0
  # The previous submap teaches the active one on points in their overlap.
  distill: true
  # Overlap points per distillation step from the student's own training samples.
  distill_points: 1024
  # More per step near the surfaces the teacher's keyframes measured, where the student's rays may not go.
  distill_surface_points: 1024
  # Distillation weight on occupancy agreement (paper: omega_g).
  w_g: 1.0
  # Distillation weight on colour agreement (paper: omega_c).
  w_c: 1.0
# Zenoh transport (loopback only by default).
zenoh:
  # First segment of every key expression.
  prefix: msn
  # Session mode of the backend: router (embedded) or client (existing routers).
  mode: router
  # Endpoints the backend listens on (loopback by default).
  listen: ['tcp/127.0.0.1:7447']
  # Routers to connect to instead of (or besides) listening.
  connect: []
  # Zenoh multicast scouting; must stay off on shared machines.
  multicast_scouting: false
  # Zenoh gossip scouting; must stay off on shared machines.
  gossip_scouting: false
  # New poses go out at once; moved poses and housekeeping wait while input keeps coming, at most this long.
  moved_poses_max_delay_s: 1.0
# The ROS 2 bridge (serve --ros2, msn-backend ros2-bridge).
ros2:
  # ROS_DOMAIN_ID: the first segment of every rmw_zenoh key.
  domain: 0
  # Namespace of the bridge's node and of its per-robot topics (<ns>/<robot>/path).
  namespace: /msn
  # ROS node name the bridge declares (ros2 node list).
  node: msn_backend
  # frame_id of the optimized poses, the path, the loops and the map cloud.
  map_frame: map
  # A robot's odometry frame (child of map_frame on /tf); {robot} is replaced.
  odom_frame: '{robot}/odom'
  # QoS history depth of every publisher and subscription (KEEP_LAST).
  depth: 10
  # A robot's Path and the loop markers go out at most this often (and last state).
  path_period_s: 0.2
  # The map's PointCloud2 goes out this often while the mapping node runs; 0 never.
  cloud_period_s: 5.0
  # Image scale of the renders the map cloud is sampled from (one per submap).
  cloud_scale: 0.125
  # ROS 2 topics coming in, one entry per robot (see configs/ros2-example.yaml).
  inputs: []
