"""Programs built on the estimation core and the runtime: calibration, monitor, replay."""
