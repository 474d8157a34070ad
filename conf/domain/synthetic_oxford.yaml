# Oxford-like: dense urban blocks, a SICK-like sensor with few rings and short range.
name: oxford_like
source:
  kind: synthetic
  world: urban_blocks
  sensor: sick
  preset: ${data.preset}
  seed: 101
  heading_noise: 1.0    # a submap's frame follows 20 m of smoothed trajectory, steadier than one scan's yaw
thresholds: {train_positive: 10, train_negative: 50, test: 25}   # paper, Oxford
