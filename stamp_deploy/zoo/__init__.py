"""The model zoo: definitions (data), cards, registry and training of zoo entries."""
