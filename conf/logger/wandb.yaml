# wandb tracking, with the CSV logger kept on. Offline when WANDB_MODE=offline or no API key is
# configured (sync from a login node with slurm/wandb_sync.sh). One wandb run per protocol run,
# grouped by sweep study; its id lives in the run folder, so a requeued run continues it.
defaults:
  - csv

wandb:
  _target_: kdfplus_pl.loggers.make_wandb_logger
  project: kdfplus-pl
  entity: null
  group: ${oc.select:sweep.study,null}
  tags: []
