csv:
  _target_: kdfplus_pl.loggers.ResumableCSVLogger
  name: logs
  version: ""
