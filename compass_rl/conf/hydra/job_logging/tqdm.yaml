# The recipes' logging: every message on stderr, one per line, written through tqdm so that
# progress bars stay whole; stdout carries only the recipes' JSON results.
# (python's logging.config.dictConfig schema, version 1)
version: 1
formatters:
  plain:
    # the message alone
    format: '%(message)s'
handlers:
  console:
    # tqdm.write to stderr (compass_rl/log.py)
    class: compass_rl.log.TqdmHandler
    # the formatter above
    formatter: plain
root:
  # INFO and above: progress messages, warnings, errors
  level: INFO
  # the one handler above
  handlers: [console]
# keep the loggers libraries made before hydra configured logging
disable_existing_loggers: false
