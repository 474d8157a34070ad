# Oxford-like: dense urban blocks, a SICK-like sensor with few rings and short range.
name: oxford_like
source:
  kind: synthetic
  world: urban_blocks
  sensor: sick
  preset: ${data.preset}
  seed: 101
thresholds: {train_positive: 10, train_negative: 50, test: 25}   # paper, Oxford
