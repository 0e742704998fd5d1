"""The package version, on the ground floor so every layer can read it without importing the front door."""

__version__ = "0.1.0"
