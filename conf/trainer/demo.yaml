_target_: lightning.Trainer
max_epochs: 16
accelerator: cpu
devices: 1
enable_progress_bar: true
enable_model_summary: false
num_sanity_val_steps: 0
log_every_n_steps: 10
