"""hvsc: the application layer (command line, runs, logs, reports)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hvsc")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0+unknown"
