"""hvsc: the application layer (command line, runs, logs, reports) and the
Python API (``import hvsc``: :mod:`hvsc.api`, docs/api.md)."""

from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("hvsc")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0+unknown"

API = ("Result", "SweepResult", "figures", "hil", "load_scenario", "plot", "plot_names", "run",
       "sweep")  # fmt: skip


def __getattr__(name: str) -> Any:
    """The API on first use: ``hvsc --help`` does not import the simulator."""
    if name in API:
        from hvsc import api

        return getattr(api, name)
    raise AttributeError(f"module 'hvsc' has no attribute {name!r}")


__all__ = ["__version__", *API]
