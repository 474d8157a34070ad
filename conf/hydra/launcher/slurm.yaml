# Plain multiruns (seeds × methods) as SLURM job arrays through Hydra's submitit launcher:
#   kdfplus-train -m hydra/launcher=slurm method=finetune,kdf,kdf_plus seed=0,1,2 trainer=gpu
# Requeue on this path is submitit's (it resubmits the same task on preemption / timeout), so
# Lightning's own auto-requeue is switched off through KDFPLUS_REQUEUE_OWNER (exactly one owner).
defaults:
  - submitit_slurm

timeout_min: 1440
gpus_per_node: 1
tasks_per_node: 1
cpus_per_task: 8
mem_gb: 64
max_num_timeout: 3
array_parallelism: 64
setup:
  - export KDFPLUS_REQUEUE_OWNER=submitit
  - export WANDB_MODE=${oc.env:WANDB_MODE,offline}
