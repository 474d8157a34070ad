# In-house-like: a suburb, a Velodyne-32-like sensor.
name: inhouse_like
source:
  kind: synthetic
  world: suburb
  sensor: velodyne32
  preset: ${data.preset}
  generator: ${data.generator}
  seed: 404
thresholds: {train_positive: 10, train_negative: 50, test: 25}   # paper, In-house
