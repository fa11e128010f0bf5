"""``__version__``: the installed distribution's version, for any module to import without
importing the package's ``__init__`` (which imports the whole pipeline)."""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("pcnormal")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0+local"
