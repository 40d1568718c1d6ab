"""The package version, in a module of its own so that any module can read it.

``mspp_torchrl.__version__`` is the same string; the package root re-exports it from here (the
root sits at the top of the layer order of ``CONTRIBUTING.md``, so modules below it read the
version here rather than importing the root).

Examples:
    >>> from mspp_torchrl.version import __version__
    >>> import mspp_torchrl
    >>> __version__ == mspp_torchrl.__version__
    True
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
