# For tests of checkpoints, resume and logs: one short epoch (fast_dev_run switches those off).
_target_: lightning.Trainer
max_epochs: 1
limit_train_batches: 3
accelerator: cpu
devices: 1
enable_progress_bar: false
enable_model_summary: false
num_sanity_val_steps: 0
log_every_n_steps: 1
