"""Power flows: the exact radial and unbalanced ones, and the linear models."""
