"""MSPP (Multi-Step Pruning Policy) as TorchRL components."""

__version__ = "0.1.0"
