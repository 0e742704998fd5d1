"""Model parts (pure torch): BEV encoders, fusion layers, task heads, and the
agent-model interface they compose into (see :mod:`stamp_deploy.models.agent`)."""
