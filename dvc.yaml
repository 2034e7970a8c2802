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
      - data/raw/sim
      - reports/sim_calibration.md:
          cache: false
    metrics:
      - reports/sim_calibration.json:
          cache: false
