"""Bellwether: a benchmark and robustness harness for value-based RL agents on TorchRL."""

__version__ = "0.1.0"
