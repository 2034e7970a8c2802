# The data flow, top to bottom. Each stage lists exactly the params it reads and the
# modules its code imports (tests/test_stage_deps.py checks both ways).
stages:
  simulate:
    cmd: python stages/simulate.py
    deps:
      - stages/simulate.py
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/ros2msgs.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/registry.py
      - src/hapticguide/sim/__init__.py
      - src/hapticguide/sim/depth.py
      - src/hapticguide/sim/gait.py
      - src/hapticguide/sim/intent.py
      - src/hapticguide/sim/participants.py
      - src/hapticguide/sim/physics.py
      - src/hapticguide/sim/recorder.py
      - src/hapticguide/sim/room.py
      - src/hapticguide/sim/simulate.py
      - src/hapticguide/sim/truth.py
    params:
      - sim
      - ingest.tick_hz
      - calibration.spread_points
      - calibration.spread_replicas
      - calibration.spread_horizon_s
      - calibration.truth_file
    outs:
      - ${sim.out_dir}
      - ${calibration.truth_file}
  calibrate:
    cmd: python stages/calibrate.py
    deps:
      - stages/calibrate.py
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/predictions.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/evaluation/__init__.py
      - src/hapticguide/evaluation/baselines.py
      - src/hapticguide/evaluation/metrics.py
      - src/hapticguide/evaluation/uncertainty.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/registry.py
      - src/hapticguide/sim/__init__.py
      - src/hapticguide/sim/calibration.py
      - src/hapticguide/sim/truth.py
      - ${calibration.truth_file}
    params:
      - calibration.max_delay_steps
      - calibration.truth_file
      - calibration.report_json
      - windows.obs_steps
      - windows.pred_steps
    metrics:
      - ${calibration.report_json}:
          cache: false
  sync:
    cmd: python stages/sync.py
    deps:
      - stages/sync.py
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/ingest/__init__.py
      - src/hapticguide/data/ingest/cdr.py
      - src/hapticguide/data/ingest/depth.py
      - src/hapticguide/data/ingest/mcap_scan.py
      - src/hapticguide/data/ingest/resample.py
      - src/hapticguide/data/ingest/streams.py
      - src/hapticguide/data/ingest/sync.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/sync.py
      - src/hapticguide/registry.py
      - ${ingest.raw_dir}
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
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/features.py
      - src/hapticguide/data/folds.py
      - src/hapticguide/data/normalize.py
      - src/hapticguide/data/windows.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/windows.py
      - src/hapticguide/registry.py
      - ${windows.synced_dir}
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
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/folds.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/io.py
      - src/hapticguide/models/__init__.py
      - src/hapticguide/models/checkpoints.py
      - src/hapticguide/models/vae.py
      - src/hapticguide/models/vae_training.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/depth_latents.py
      - src/hapticguide/pipeline/stage_identity.py
      - src/hapticguide/pipeline/tracking.py
      - src/hapticguide/registry.py
      - ${windows.synced_dir}
      - ${folds.out}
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
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/folds.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/io.py
      - src/hapticguide/models/__init__.py
      - src/hapticguide/models/checkpoints.py
      - src/hapticguide/models/vae.py
      - src/hapticguide/models/vae_training.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/depth_latents.py
      - src/hapticguide/pipeline/stage_identity.py
      - src/hapticguide/pipeline/tracking.py
      - src/hapticguide/registry.py
      - ${windows.synced_dir}
      - ${folds.out}
      - ${vae.models_dir}/${item.protocol}
    params:
      - vae
    outs:
      - ${vae.latents_dir}/${item.protocol}
  train:
    # one stage per (protocol, variant), so a variant reruns only when what it reads
    # changed: `inputs` is the data only that variant reads (the protocol's depth latents
    # for the variants with depth; the windows, already a dep, for the others)
    foreach:
      seen-R: {protocol: seen, variant: R, inputs: "${windows.out_dir}"}
      seen-RH: {protocol: seen, variant: RH, inputs: "${windows.out_dir}"}
      seen-RD: {protocol: seen, variant: RD, inputs: "${vae.latents_dir}/seen"}
      seen-RHD: {protocol: seen, variant: RHD, inputs: "${vae.latents_dir}/seen"}
      unseen-R: {protocol: unseen, variant: R, inputs: "${windows.out_dir}"}
      unseen-RH: {protocol: unseen, variant: RH, inputs: "${windows.out_dir}"}
      unseen-RD: {protocol: unseen, variant: RD, inputs: "${vae.latents_dir}/unseen"}
      unseen-RHD: {protocol: unseen, variant: RHD, inputs: "${vae.latents_dir}/unseen"}
    do:
      cmd: python stages/train.py ${item.protocol} ${item.variant}
      deps:
        - stages/train.py
        - src/hapticguide/__init__.py
        - src/hapticguide/cli.py
        - src/hapticguide/config.py
        - src/hapticguide/data/__init__.py
        - src/hapticguide/data/features.py
        - src/hapticguide/data/fold_inputs.py
        - src/hapticguide/data/folds.py
        - src/hapticguide/data/normalize.py
        - src/hapticguide/data/predictions.py
        - src/hapticguide/data/schema.py
        - src/hapticguide/data/windows.py
        - src/hapticguide/evaluation/__init__.py
        - src/hapticguide/evaluation/training_curves.py
        - src/hapticguide/evaluation/uncertainty.py
        - src/hapticguide/geometry.py
        - src/hapticguide/io.py
        - src/hapticguide/models/__init__.py
        - src/hapticguide/models/adam_kernel.py
        - src/hapticguide/models/checkpoints.py
        - src/hapticguide/models/fold_model.py
        - src/hapticguide/models/frozen_head.py
        - src/hapticguide/models/gaussian_head.py
        - src/hapticguide/models/gru.py
        - src/hapticguide/models/gru_gates.py
        - src/hapticguide/models/regularization.py
        - src/hapticguide/models/stacked_gru.py
        - src/hapticguide/models/stacked_training.py
        - src/hapticguide/pipeline/__init__.py
        - src/hapticguide/pipeline/gru_models.py
        - src/hapticguide/pipeline/gru_pyfunc.py
        - src/hapticguide/pipeline/run_journal.py
        - src/hapticguide/pipeline/stage_identity.py
        - src/hapticguide/pipeline/tracking.py
        - src/hapticguide/pipeline/train.py
        - src/hapticguide/registry.py
        - ${windows.out_dir}
        - ${folds.out}
        - ${folds.norm_dir}
        - ${item.inputs}
      params:
        - train
        - ingest.tick_hz
        - tracking.journal_dir
      outs:
        - ${tracking.journal_dir}/train@${item.protocol}-${item.variant}.json
        - ${train.models_dir}/${item.protocol}-${item.variant}
        - ${train.models_dir}/${item.protocol}-gauss_${item.variant}
        - ${train.predictions_dir}/${item.protocol}/${item.variant}
        - ${train.predictions_dir}/${item.protocol}/gauss_${item.variant}
      metrics:
        - ${train.report_dir}/${item.protocol}-${item.variant}.json:
            cache: false
  ridge:
    matrix:
      protocol: [seen, unseen]
    cmd: python stages/ridge.py ${item.protocol}
    deps:
      - stages/ridge.py
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/features.py
      - src/hapticguide/data/fold_inputs.py
      - src/hapticguide/data/folds.py
      - src/hapticguide/data/normalize.py
      - src/hapticguide/data/predictions.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/data/windows.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/ridge.py
      - src/hapticguide/pipeline/run_journal.py
      - src/hapticguide/pipeline/stage_identity.py
      - src/hapticguide/pipeline/tracking.py
      - src/hapticguide/registry.py
      - ${windows.out_dir}
      - ${folds.out}
      - ${folds.norm_dir}
      - ${vae.latents_dir}/${item.protocol}
    params:
      - ridge
      - train.modalities
      - tracking.journal_dir
    outs:
      - ${tracking.journal_dir}/ridge@${item.protocol}.json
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
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/features.py
      - src/hapticguide/data/folds.py
      - src/hapticguide/data/predictions.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/data/windows.py
      - src/hapticguide/evaluation/__init__.py
      - src/hapticguide/evaluation/baselines.py
      - src/hapticguide/evaluation/uncertainty.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/baselines.py
      - src/hapticguide/pipeline/run_journal.py
      - src/hapticguide/pipeline/stage_identity.py
      - src/hapticguide/pipeline/tracking.py
      - src/hapticguide/registry.py
      - ${windows.out_dir}
      - ${folds.out}
    params:
      - baselines
      - tracking.journal_dir
    outs:
      - ${tracking.journal_dir}/baselines@${item.protocol}.json
      - ${train.predictions_dir}/${item.protocol}/delayed_robot
      - ${train.predictions_dir}/${item.protocol}/const_velocity
      - ${train.predictions_dir}/${item.protocol}/const_relative
  adapt:
    # one stage per variant of adapt.modalities; `inputs` as for train (the unseen latents
    # for a variant with depth)
    foreach:
      R: {variant: R, inputs: "${windows.out_dir}"}
    do:
      cmd: python stages/adapt.py ${item.variant}
      deps:
        - stages/adapt.py
        - src/hapticguide/__init__.py
        - src/hapticguide/cli.py
        - src/hapticguide/config.py
        - src/hapticguide/data/__init__.py
        - src/hapticguide/data/features.py
        - src/hapticguide/data/fold_inputs.py
        - src/hapticguide/data/folds.py
        - src/hapticguide/data/normalize.py
        - src/hapticguide/data/predictions.py
        - src/hapticguide/data/schema.py
        - src/hapticguide/data/windows.py
        - src/hapticguide/evaluation/__init__.py
        - src/hapticguide/evaluation/adapt_report.py
        - src/hapticguide/evaluation/metrics.py
        - src/hapticguide/evaluation/plots.py
        - src/hapticguide/evaluation/report.py
        - src/hapticguide/evaluation/uncertainty.py
        - src/hapticguide/evaluation/verdicts.py
        - src/hapticguide/geometry.py
        - src/hapticguide/io.py
        - src/hapticguide/models/__init__.py
        - src/hapticguide/models/adam_kernel.py
        - src/hapticguide/models/adaptation.py
        - src/hapticguide/models/checkpoints.py
        - src/hapticguide/models/fold_model.py
        - src/hapticguide/models/gaussian_head.py
        - src/hapticguide/models/gru.py
        - src/hapticguide/models/gru_gates.py
        - src/hapticguide/models/regularization.py
        - src/hapticguide/models/stacked_gru.py
        - src/hapticguide/models/stacked_training.py
        - src/hapticguide/pipeline/__init__.py
        - src/hapticguide/pipeline/adapt.py
        - src/hapticguide/pipeline/stage_identity.py
        - src/hapticguide/pipeline/tracking.py
        - src/hapticguide/registry.py
        - ${windows.out_dir}
        - ${folds.out}
        - ${folds.norm_dir}
        - ${item.inputs}
        - ${train.models_dir}/unseen-${item.variant}
        - ${train.predictions_dir}/seen/${item.variant}
      params:
        - adapt
        - train.grad_clip
        - train.seeds
        - train.threads
      outs:
        - ${adapt.out_dir}/${item.variant}
        - ${adapt.report_dir}/${item.variant}.md:
            cache: false
        - ${adapt.report_dir}/${item.variant}.png:
            cache: false
      metrics:
        - ${adapt.report_dir}/${item.variant}.json:
            cache: false
  report:
    # files only: the track stage puts the report into MLflow
    cmd: python stages/report.py --no-mlflow
    deps:
      - stages/report.py
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/features.py
      - src/hapticguide/data/predictions.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/data/windows.py
      - src/hapticguide/evaluation/__init__.py
      - src/hapticguide/evaluation/baselines.py
      - src/hapticguide/evaluation/metrics.py
      - src/hapticguide/evaluation/paper_ratios.py
      - src/hapticguide/evaluation/replica_spread.py
      - src/hapticguide/evaluation/report.py
      - src/hapticguide/evaluation/report_figures.py
      - src/hapticguide/evaluation/shot_calibration.py
      - src/hapticguide/evaluation/uncertainty.py
      - src/hapticguide/evaluation/uncertainty_report.py
      - src/hapticguide/evaluation/unseen_participants.py
      - src/hapticguide/evaluation/verdicts.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/report.py
      - src/hapticguide/pipeline/stage_identity.py
      - src/hapticguide/pipeline/tracking.py
      - src/hapticguide/registry.py
      - src/hapticguide/sim/__init__.py
      - src/hapticguide/sim/calibration.py
      - src/hapticguide/sim/truth.py
      - ${train.predictions_dir}
      - ${windows.out_dir}
      - ${calibration.report_json}
      - ${calibration.truth_file}
    params:
      - train.predictions_dir
      - windows.out_dir
      - calibration.report_json
      - calibration.truth_file
      - adapt.shots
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
      - reports/uncertainty.md:
          cache: false
      - reports/uncertainty.json:
          cache: false
      - reports/plots:
          cache: false
    metrics:
      - reports/metrics.json:
          cache: false

  track:
    # runs on every dvc repro: the MLflow store is no input DVC can hash, so this stage
    # checks it and adds what it lacks (the journals' runs, test metrics, the report)
    cmd: python stages/track.py
    always_changed: true
    deps:
      - stages/track.py
      - src/hapticguide/__init__.py
      - src/hapticguide/cli.py
      - src/hapticguide/config.py
      - src/hapticguide/data/__init__.py
      - src/hapticguide/data/features.py
      - src/hapticguide/data/folds.py
      - src/hapticguide/data/normalize.py
      - src/hapticguide/data/predictions.py
      - src/hapticguide/data/schema.py
      - src/hapticguide/data/windows.py
      - src/hapticguide/evaluation/__init__.py
      - src/hapticguide/evaluation/baselines.py
      - src/hapticguide/evaluation/metrics.py
      - src/hapticguide/evaluation/paper_ratios.py
      - src/hapticguide/evaluation/replica_spread.py
      - src/hapticguide/evaluation/report.py
      - src/hapticguide/evaluation/report_figures.py
      - src/hapticguide/evaluation/shot_calibration.py
      - src/hapticguide/evaluation/uncertainty.py
      - src/hapticguide/evaluation/uncertainty_report.py
      - src/hapticguide/evaluation/unseen_participants.py
      - src/hapticguide/evaluation/verdicts.py
      - src/hapticguide/geometry.py
      - src/hapticguide/io.py
      - src/hapticguide/models/__init__.py
      - src/hapticguide/models/checkpoints.py
      - src/hapticguide/models/gaussian_head.py
      - src/hapticguide/models/gru.py
      - src/hapticguide/pipeline/__init__.py
      - src/hapticguide/pipeline/evaluate.py
      - src/hapticguide/pipeline/gru_models.py
      - src/hapticguide/pipeline/gru_pyfunc.py
      - src/hapticguide/pipeline/report.py
      - src/hapticguide/pipeline/run_journal.py
      - src/hapticguide/pipeline/stage_identity.py
      - src/hapticguide/pipeline/track.py
      - src/hapticguide/pipeline/tracking.py
      - src/hapticguide/registry.py
      - src/hapticguide/sim/__init__.py
      - src/hapticguide/sim/calibration.py
      - src/hapticguide/sim/truth.py
      - ${tracking.journal_dir}
      - ${train.predictions_dir}
      - reports/metrics.json
    params:
      - tracking.journal_dir
      - train.predictions_dir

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
  - reports/plots/coverage_seen.png
  - reports/plots/coverage_unseen.png
