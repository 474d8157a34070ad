# Riverside-like (MulRan): vegetation and open ground, an Ouster-64-like sensor.
name: riverside_like
source:
  kind: synthetic
  world: riverside
  sensor: ouster64
  preset: ${data.preset}
  generator: ${data.generator}
  seed: 303
thresholds: {train_positive: 10, train_negative: 20, test: 10}   # paper, MulRan
