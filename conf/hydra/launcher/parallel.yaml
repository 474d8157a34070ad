# Local parallel multiruns (joblib processes): kdfplus-train -m hydra/launcher=parallel ...
# Each run is its own process; set n_jobs to the cores you can spare (each run uses torch threads too).
defaults:
  - joblib

n_jobs: 2
