# Logs the same metrics to wandb; offline (no account needed) unless WANDB_MODE / a key says
# otherwise.
kind: wandb
project: ldpd
