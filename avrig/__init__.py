"""The ``avrig`` command line: builds configs and wires pipelines; no logic of its own."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("avrig")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"
