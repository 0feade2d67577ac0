"""Training: the joint ELBO loop, checkpoints, distributed set-up. Installed as ``wmgen.training``."""
