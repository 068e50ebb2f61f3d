# Logs the same metrics to wandb (project logger.project, default ldpd); offline (no account
# needed) unless WANDB_MODE / a key says otherwise.
kind: wandb
