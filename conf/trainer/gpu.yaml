# GPU training (one process per device; DDP when devices > 1). Lightning reads SLURM's environment.
_target_: lightning.Trainer
max_epochs: 60
accelerator: gpu
devices: 1
precision: 32-true          # or bf16-mixed: benchmarks/gpu_check.py measures its speed-up on MinkLoc3D KDF+ and on the dense backbone
num_nodes: 1
strategy: auto
enable_progress_bar: true
enable_model_summary: false
num_sanity_val_steps: 0
log_every_n_steps: 10
