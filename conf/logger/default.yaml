# CSV metrics always (run folder/metrics); wandb offline by default (no account, no network;
# `wandb sync <run folder>/wandb/offline-run-*` later). logger.mode=online needs `wandb login`.
mode: offline              # offline | online | disabled
project: psp
entity: null
log_every_batches: 1
progress_bar: true
