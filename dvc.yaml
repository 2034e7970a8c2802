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
      - ${calibration.report_md}:
          cache: false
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
