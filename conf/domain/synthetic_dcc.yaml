# DCC-like (MulRan): a campus, an Ouster-64-like sensor.
name: dcc_like
source:
  kind: synthetic
  world: campus
  sensor: ouster64
  preset: ${data.preset}
  generator: ${data.generator}
  seed: 202
  scene_change: 1.0     # campus parking lots turn over, and MulRan's DCC sequences are months apart
  heading_noise: 3.0
thresholds: {train_positive: 10, train_negative: 20, test: 10}   # paper, MulRan
