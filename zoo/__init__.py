"""Data package: the model zoo (cards and weights). Located by stamp_deploy.zoo."""
