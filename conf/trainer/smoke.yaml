# Smoke tests: Lightning's fast_dev_run (one batch; no checkpoints, no loggers).
_target_: lightning.Trainer
fast_dev_run: true
accelerator: cpu
devices: 1
enable_progress_bar: false
enable_model_summary: false
