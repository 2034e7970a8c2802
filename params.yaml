# hapticguide parameters. Every stage validates this file on start: an unknown or
# misspelled key, a negative rate or an empty list fails at once naming the key.
#
# Embedded default profile: small and fast (6 participants x 8 sessions of 20-30 s).
# Paper-scale profile (6 participants x 150 sessions, 500 GRU epochs): see README,
# "Paper-scale profile" -- it is a set of `dvc exp run -S` overrides of these values.

sim:
  seed: 1
  out_dir: data/raw/sim
  participants: [p01, p02, p03, p04, p05, p06]
  sessions_per_participant: 8
  duration_s: [20.0, 30.0]        # each session's length, drawn uniformly
  physics_hz: 200                 # internal integration rate (>= 100 Hz)
  workers: 2                      # parallel worker processes
  room_m: 6.0                     # square room, walls at 0 and room_m
  start_time_ns: 1700000000000000000   # clock of the first session; sessions 1 h apart
  robot:                          # differential-drive guide + random-waypoint follower
    wheel_base_m: 0.30
    speed_m_s: [0.22, 0.45]       # cruise speeds the follower chooses from
    speed_change_m_s: 0.04        # std of the cruise-speed change at each waypoint
    max_turn_rate_rad_s: 0.6
    min_turn_radius_m: 0.6
    max_accel_m_s2: 0.2
    max_lateral_accel_m_s2: 0.35  # slows down in curves
    stop_probability: 0.1         # chance of a stop at a waypoint
    stop_duration_s: [0.5, 2.0]
    wheel_lag_s: 0.12             # first-order wheel response to commands
    wheel_noise: 0.02             # relative wheel slip (std)
    lookahead_m: 0.5
    waypoint_spacing_m: [1.5, 3.0]
    waypoint_turn_std_deg: 40.0
    wall_margin_m: 0.9
    device_offset_m: 0.30         # haptic device origin behind the robot centre
    footprint_radius_m: 0.40      # the robot's body against a wall: a disc about its centre
                                  #   that covers the haptic device and its workspace
    wall_buffer_m: 0.08           # clearance the wall rules keep beyond the footprint, for
                                  #   the wheels' lag and slip (which ate up to 3.8 cm of a
                                  #   5 cm buffer over 288 sessions)
  haptic:                         # F = -k r - b dr/dt, paper eq. (1)
    stiffness_n_m: 500.0
    damping_ns_m: 30.0
    workspace_radius_m: 0.08
  population:                     # per-participant traits, drawn uniformly per participant
    reaction_delay_s: [0.18, 0.32]
    force_gain_m_s_per_n: [0.006, 0.012]  # pace change per newton of felt pull
    pace_time_constant_s: [0.5, 0.8]
    pace_adaptation_s: [1.0, 2.0]         # habitual speed adapts to the walked speed
    heading_gain_per_s: [2.5, 4.0]        # turn rate per radian of felt handle bearing
    anticipation_s: [0.2, 0.5]            # extrapolation of the felt force
    max_turn_rate_deg_s: [50.0, 90.0]
    max_speed_m_s: [0.9, 1.2]
    arm_reach_m: [0.40, 0.52]             # hand ahead of the torso (preferred distance)
    hand_lateral_m: [-0.20, -0.12]        # right hand: torso walks left of the handle
    step_width_m: [0.10, 0.15]            # lateral distance between the feet (sets sway)
    yaw_osc_deg: [3.0, 5.5]               # torso yaw oscillation amplitude
    cadence_scale: [0.9, 1.1]             # x (1.1 steps/s at 0.3 m/s ... 1.8 at 1 m/s)
    lean_m_per_n: [0.0005, 0.0015]        # forward lean per newton of pull
    body_scale: [0.92, 1.08]              # body size (depth rendering, marker height)
    step_time_cv: [0.03, 0.06]            # step-to-step variation of step time (relative)
    step_width_sd_m: [0.01, 0.02]         # lateral foot-placement error per step
    step_length_cv: [0.03, 0.07]          # step-to-step variation of step length (relative)
    pace_noise_m_s: [0.08, 0.12]          # preferred-pace drift (Ornstein-Uhlenbeck std)
    pace_noise_tau_s: [1.0, 2.0]          #   and its time constant
    turn_noise_deg_s: [8.0, 14.0]         # preferred-turn-rate drift (OU std, deg/s)
    turn_noise_tau_s: [0.7, 1.3]          #   and its time constant
    hesitation_probability: [0.2, 0.5]    # chance to hesitate at a turn onset or a stop
    hesitation_s: [0.3, 0.7]              # mean hesitation length
    turn_gain_sd: [0.1, 0.25]             # over-/under-turning: heading gain std per turn
    session_variation: 0.06               # day-to-day relative std of every trait but size
  sensors:
    mocap_hz: 100.0
    mocap_noise_m: 0.0008
    mocap_yaw_noise_deg: 0.3
    mocap_latency_ms: [2.0, 6.0]
    occlusion_rate_hz: 0.1                # marker occlusions (no message) per second
    occlusion_duration_s: [0.05, 0.4]
    haptic_hz: 100.0
    haptic_noise_m: 0.00001
    haptic_latency_ms: [0.5, 2.0]
    cmd_hz: 10.0
    cmd_latency_ms: [0.5, 3.0]
    depth_hz: 4.0                         # frames per second (triggered: once per tick)
    depth_camera: triggered               # triggered at the tick (the paper's synchronized
                                          #   acquisition) or free (free-running, random phase)
    depth_exposure_ms: 6.0                # triggered: stamped mid-exposure, before the tick
    depth_jitter_ms: 8.0                  # free: stamp jitter
    depth_latency_ms: [25.0, 60.0]
    depth_drop_probability: 0.01
    stamp_jitter_ms: 0.3

ingest:
  raw_dir: data/raw/sim           # every *.mcap below it is one session
  out_dir: data/synced
  report: reports/sync.json
  tick_hz: 4.0                    # the paper's 250 ms time step
  time_source: header             # header stamps where a type has them, else log time
  topics:                         # logical stream -> topic (message type read from the file)
    robot_pose: /vicon/robot/pose
    human_pose: /vicon/human/pose
    robot_cmd: /cmd_vel
    haptic: /haptic/position      # null when the robot has no haptic device
    depth: /camera/depth/image_raw  # null when the robot has no depth camera
  wheel_base_m: 0.30              # converts (v, omega) commands to wheel speeds v_l, v_r
  max_gap_s: 0.5                  # no interpolation across a longer gap: segment split
  depth_tolerance_s: 0.3          # newest depth frame at most this old at the tick, else
                                  # null (over one 4 fps frame period: a free-running camera)
  depth_size: [64, 48]            # width, height of the downsampled depth (VAE input): the
                                  #   feet fill a cell in 97 % of frames (32x24: 80 %), for 4x
                                  #   the VAE cost (bench/results/depth_visibility.json)
  min_ticks: 20                   # a session with fewer valid ticks is skipped (too short)
  on_error: fail                  # fail: stop at the first bad file; skip: report and go on
  workers: 2

windows:
  obs_steps: 8                    # T_obs
  pred_steps: 12                  # T_pred
  robot_history_steps: 4          # robot ticks kept before each window (robot deltas, baseline)
  synced_dir: data/synced
  out_dir: data/windows
  max_rows_per_shard: 20000

folds:
  seed: 7
  seen_folds: 5                   # `seen`: 5 folds split by session, stratified by participant
  val_fraction: 0.15              # share of training sessions held out for model selection
  out: data/folds.json
  norm_dir: data/norm

vae:                              # depth VAE, one per fold, training-session frames only
  epochs: 5                       # paper: 100. Ours 5, not 10: the D variants' val loss
                                  #   was no worse (-0.29 % mean, vae5 in
                                  #   reports/experiments/regularization), about 40 s less
  batch_size: 64
  lr: 0.001                       # paper: Adam 1e-3
  latent_dim: 5                   # paper: latent size 5
  beta: 1.0                       # weight of the KL term
  max_depth_mm: 4500              # depth scaling range (valid pixels -> (0, 1], invalid = 0)
  seed: 1
  threads: 2                      # CPU threads (the convolutions use both cores)
  models_dir: models/vae
  latents_dir: data/latents

train:                            # the paper's residual two-layer GRU
  modalities: [R, RH, RD, RHD]    # variants: R, R+H, R+D, R+H+D; one dvc.yaml train
                                  #   stage each (edit both together: a test checks)
  max_epochs: 500                 # paper: 500 (ours: the checkpoint is the best validation epoch)
  patience: 5                     # ours: stop after this many epochs without a better val loss.
                                  #   5, not 8: 17 % fewer model-epochs for a +0.29 % mean val
                                  #   loss, read exactly off the noiseD sweep's histories
                                  #   (reports/experiments/regularization)
  batch_size: 32                  # not in the paper. Whole train stages, seen R and unseen
                                  #   R+H (bench/results/batch.json): 128 is slower and worse
                                  #   on val loss. 64 at lr 5e-3 on all 8 variants
                                  #   (batch_variants.json): 4 % less stage time in all, but
                                  #   a higher val loss for 6 of 8 (up to +2.4 %), so 32
  lr: 0.003                       # paper: Adam 1e-3 (ours 3e-3: converges in fewer epochs)
  lr_factor: 0.5                  # ours: lr x factor after more than lr_patience epochs
  lr_patience: 2                  #   without a better val loss (1.0: constant, the paper's)
  hidden: 64                      # paper: 64 for both GRU cells
  grad_clip: 5.0                  # paper: gradient-norm clip 5, per model (adaptation too)
  # ours, chosen on validation windows by the sweep of reports/experiments/regularization
  # (all zero is the paper's training): noise on the depth latent lowered the D variants'
  # val loss by 1.8-4.1 % (mean over all 8 variants -1.39 %; dropout of D -1.15 %, weight
  # decay 0.05 -0.56 %, 0.01 -0.18 %) and left R and R+H as they were
  weight_decay: 0.0               # decoupled weight decay (AdamW); 0: the paper's Adam
  dropout: 0.0                    # dropout between the two GRU cells (training only)
  input_dropout: {P: 0.0, H: 0.0, D: 0.0}  # dropout of each observed state group
  input_noise: {P: 0.0, H: 0.0, D: 0.3}    # Gaussian noise std (normalized units)
  seeds: 3                        # a count (seeds 1..N) or a list; one model per fold and seed.
                                  #   Ours: 3, so every verdict has a seed SD and is decided;
                                  #   -S train.seeds=1 is the fast check (verdicts between
                                  #   trained models then read "undecided (1 seed)")
  device: auto                    # auto: CUDA when present, else CPU
  gaussian_head: joint            # joint: each Gaussian-head model trained end to end by NLL
                                  #   (about 1 min per stage); frozen: its spread layer fitted
                                  #   on the trained point model (about 4 s, its mean the
                                  #   point model's; validation NLL +0.04 on average, worse in
                                  #   7 of 8 stages: reports/experiments/frozen_head)
  threads: 2                      # CPU threads: the stacked GRU's batched products use both
  models_dir: models/gru
  predictions_dir: data/predictions
  report_dir: reports/training     # <protocol>-<variant>.json: validation loss and epochs

baselines:
  methods: [delayed_robot, const_velocity, const_relative]
  max_delay_steps: 11             # delayed-robot n search range (<= obs - 1 + robot history)

ridge:                            # ours: linear reference on each GRU variant's inputs
  penalties: [0.001, 0.01, 0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0]  # chosen on val sessions

adapt:                            # ours: few-shot adaptation to a held-out participant (unseen)
  modalities: [R]                 # variants adapted (each in train.modalities; one
                                  #   dvc.yaml adapt stage each, as for train)
  shots: [1, 2, 4]                # k: the participant's first k sessions in recording order
                                  #   adapt; its sessions after the largest k are evaluated
  methods: [finetune_head, finetune_last, finetune_all, reptile]
  max_steps: 40                   # Adam steps at most; the best validation loss is kept,
  eval_every: 5                   #   step 0 (unadapted) included, so never worse on it
  lr: 0.001
  batch_size: 32
  val_fraction: 0.25              # last quarter of each adaptation session's windows
  reptile:                        # meta-learned start (Reptile) from the unseen model, on
    iterations: 60                #   the fold's training participants only
    inner_steps: 8
    task_sessions: 2
    meta_lr: 0.5
  out_dir: data/adapt              # prediction files: <out_dir>/<variant>/unseen/<method>/
  report_dir: reports/adaptation  # <variant>.md, <variant>.json (DVC metric), <variant>.png

calibration:
  max_delay_steps: 16             # search range of the delayed-robot baseline's n
  spread_points: 1                # the person's true future: branch ticks per session,
  spread_replicas: 20             #   futures per tick (the recorded one and 19 replays
                                  #   with other person noise; the report compares them
                                  #   with the predicted Gaussians: 20+ for a stable spread),
  spread_horizon_s: 3.0           #   and how far ahead (12 ticks, as predicted)
  truth_file: data/sim_truth.parquet  # written by simulate: true paths and futures
  report_json: reports/sim_calibration.json

tracking:                         # MLflow (docs/tracking.md): what train, ridge and baselines
  journal_dir: data/tracking      #   log, one <stage>.json each, so the track stage can give
                                  #   any store (a new mlflow.db, a server) the runs it lacks
