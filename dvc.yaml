# The data flow, top to bottom. Each stage lists exactly the params it reads.
stages:
  simulate:
    cmd: python stages/simulate.py
    deps:
      - stages/simulate.py
      - src/hapticguide/sim
      - src/hapticguide/config.py
      - src/hapticguide/ros2msgs.py
      - src/hapticguide/geometry.py
      - src/hapticguide/baselines.py
      - src/hapticguide/metrics.py
    params:
      - sim
      - ingest.tick_hz
      - windows
      - calibration
    outs:
      - ${sim.out_dir}
    metrics:
      - ${calibration.report_json}:
          cache: false
  sync:
    cmd: python stages/sync.py
    deps:
      - stages/sync.py
      - ${ingest.raw_dir}
      - src/hapticguide/ingest
      - src/hapticguide/schema.py
      - src/hapticguide/config.py
      - src/hapticguide/geometry.py
    params:
      - ingest
    outs:
      - ${ingest.out_dir}
    metrics:
      - ${ingest.report}:
          cache: false
  windows:
    cmd: python stages/windows.py
    deps:
      - stages/windows.py
      - ${windows.synced_dir}
      - src/hapticguide/windows.py
      - src/hapticguide/folds.py
      - src/hapticguide/normalize.py
      - src/hapticguide/geometry.py
      - src/hapticguide/config.py
    params:
      - windows
      - folds
    outs:
      - ${windows.out_dir}
      - ${folds.out}
      - ${folds.norm_dir}
  vae:
    matrix:
      protocol: [seen, unseen]
    cmd: python stages/vae.py ${item.protocol}
    deps:
      - stages/vae.py
      - ${windows.synced_dir}
      - ${folds.out}
      - src/hapticguide/models/vae.py
      - src/hapticguide/depth_latents.py
      - src/hapticguide/folds.py
      - src/hapticguide/config.py
      - src/hapticguide/tracking.py
    params:
      - vae
    outs:
      - ${vae.models_dir}/${item.protocol}
  latents:
    matrix:
      protocol: [seen, unseen]
    cmd: python stages/latents.py ${item.protocol}
    deps:
      - stages/latents.py
      - ${windows.synced_dir}
      - ${folds.out}
      - ${vae.models_dir}/${item.protocol}
      - src/hapticguide/models/vae.py
      - src/hapticguide/depth_latents.py
      - src/hapticguide/folds.py
    params:
      - vae
    outs:
      - ${vae.latents_dir}/${item.protocol}
  train:
    matrix:
      protocol: [seen, unseen]
      modality: ${train.modalities}
    cmd: python stages/train.py ${item.protocol} ${item.modality}
    deps:
      - stages/train.py
      - ${windows.out_dir}
      - ${folds.out}
      - ${folds.norm_dir}
      - ${vae.latents_dir}/${item.protocol}
      - src/hapticguide/train.py
      - src/hapticguide/stacked_training.py
      - src/hapticguide/models/gru.py
      - src/hapticguide/models/stacked_gru.py
      - src/hapticguide/baselines.py
      - src/hapticguide/predictions.py
      - src/hapticguide/tracking.py
      - src/hapticguide/windows.py
      - src/hapticguide/normalize.py
      - src/hapticguide/folds.py
      - src/hapticguide/geometry.py
      - src/hapticguide/config.py
      - src/hapticguide/metrics.py
      - src/hapticguide/schema.py
    params:
      - train
      - ingest.tick_hz
    outs:
      - ${train.models_dir}/${item.protocol}-${item.modality}
      - ${train.predictions_dir}/${item.protocol}/${item.modality}
  ridge:
    matrix:
      protocol: [seen, unseen]
    cmd: python stages/ridge.py ${item.protocol}
    deps:
      - stages/ridge.py
      - ${windows.out_dir}
      - ${folds.out}
      - ${folds.norm_dir}
      - ${vae.latents_dir}/${item.protocol}
      - src/hapticguide/ridge.py
      - src/hapticguide/train.py
      - src/hapticguide/stacked_training.py
      - src/hapticguide/models/gru.py
      - src/hapticguide/models/stacked_gru.py
      - src/hapticguide/schema.py
      - src/hapticguide/metrics.py
      - src/hapticguide/baselines.py
      - src/hapticguide/baseline_stage.py
      - src/hapticguide/predictions.py
      - src/hapticguide/tracking.py
      - src/hapticguide/windows.py
      - src/hapticguide/normalize.py
      - src/hapticguide/folds.py
      - src/hapticguide/geometry.py
      - src/hapticguide/config.py
    params:
      - ridge
      - train.modalities
    outs:
      - ${train.predictions_dir}/${item.protocol}/ridge_R
      - ${train.predictions_dir}/${item.protocol}/ridge_RH
      - ${train.predictions_dir}/${item.protocol}/ridge_RD
      - ${train.predictions_dir}/${item.protocol}/ridge_RHD
  baselines:
    matrix:
      protocol: [seen, unseen]
    cmd: python stages/baselines.py ${item.protocol}
    deps:
      - stages/baselines.py
      - ${windows.out_dir}
      - ${folds.out}
      - src/hapticguide/baselines.py
      - src/hapticguide/baseline_stage.py
      - src/hapticguide/predictions.py
      - src/hapticguide/tracking.py
      - src/hapticguide/geometry.py
      - src/hapticguide/windows.py
      - src/hapticguide/folds.py
      - src/hapticguide/metrics.py
      - src/hapticguide/config.py
      - src/hapticguide/schema.py
    params:
      - baselines
    outs:
      - ${train.predictions_dir}/${item.protocol}/delayed_robot
      - ${train.predictions_dir}/${item.protocol}/const_velocity
      - ${train.predictions_dir}/${item.protocol}/const_relative
  report:
    cmd: python stages/report.py
    deps:
      - stages/report.py
      - ${train.predictions_dir}
      - ${windows.out_dir}
      - src/hapticguide/report.py
      - src/hapticguide/paper_ratios.py
      - src/hapticguide/unseen_participants.py
      - src/hapticguide/sim/calibration.py
      - ${calibration.report_json}
      - src/hapticguide/metrics.py
      - src/hapticguide/predictions.py
      - src/hapticguide/geometry.py
      - src/hapticguide/windows.py
      - src/hapticguide/config.py
      - src/hapticguide/tracking.py
      - src/hapticguide/schema.py
    params:
      - train.predictions_dir
      - windows.out_dir
      - calibration.report_json
    outs:
      - reports/table1.md:
          cache: false
      - reports/table2.md:
          cache: false
      - reports/ablation.md:
          cache: false
      - reports/sim_calibration.md:
          cache: false
      - reports/ratios.md:
          cache: false
      - reports/unseen_participants.md:
          cache: false
      - reports/metrics_per_fold.csv:
          cache: false
      - reports/plots:
          cache: false
    metrics:
      - reports/metrics.json:
          cache: false

plots:
  - horizon_DE_seen:
      template: linear
      x: step
      y:
        reports/plots/horizon_seen_DE_m.csv: [Baseline, R, R+H, R+D, R+H+D, ridge_R, ridge_R+H, ridge_R+D, ridge_R+H+D, const_velocity, const_relative]
      title: "seen: displacement error per prediction step [m]"
      x_label: prediction step (250 ms)
      y_label: DE [m]
  - horizon_AE_seen:
      template: linear
      x: step
      y:
        reports/plots/horizon_seen_AE_deg.csv: [Baseline, R, R+H, R+D, R+H+D, ridge_R, ridge_R+H, ridge_R+D, ridge_R+H+D, const_velocity, const_relative]
      title: "seen: angle error per prediction step [deg]"
      x_label: prediction step (250 ms)
      y_label: AE [deg]
  - horizon_DE_unseen:
      template: linear
      x: step
      y:
        reports/plots/horizon_unseen_DE_m.csv: [Baseline, R, R+H, R+D, R+H+D, ridge_R, ridge_R+H, ridge_R+D, ridge_R+H+D, const_velocity, const_relative]
      title: "unseen: displacement error per prediction step [m]"
      x_label: prediction step (250 ms)
      y_label: DE [m]
  - horizon_AE_unseen:
      template: linear
      x: step
      y:
        reports/plots/horizon_unseen_AE_deg.csv: [Baseline, R, R+H, R+D, R+H+D, ridge_R, ridge_R+H, ridge_R+D, ridge_R+H+D, const_velocity, const_relative]
      title: "unseen: angle error per prediction step [deg]"
      x_label: prediction step (250 ms)
      y_label: AE [deg]
  - reports/plots/horizon_seen.png
  - reports/plots/horizon_unseen.png
  - reports/plots/trajectories_seen.png
  - reports/plots/trajectories_unseen.png
