"""stamp: Scalable Task- And Model-agnostic collaborative Perception, as a toolkit."""

__version__ = "0.1.0"
