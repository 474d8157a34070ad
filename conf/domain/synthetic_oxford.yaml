# Oxford-like: dense urban blocks seen by a push-broom SICK LMS-151, accumulated into 20 m submaps.
name: oxford_like
source:
  kind: synthetic
  world: urban_blocks
  sensor: sick
  preset: ${data.preset}
  generator: ${data.generator}
  seed: 101
  heading_noise: 1.0    # a submap's frame follows 20 m of smoothed trajectory, steadier than one scan's yaw
  reverse_every: 0      # Oxford RobotCar's runs follow the route in one direction (MulRan and In-house do not)
thresholds: {train_positive: 10, train_negative: 50, test: 25}   # paper, Oxford
