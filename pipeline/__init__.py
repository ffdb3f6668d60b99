"""solnav-pipeline: VLN-CE episodes to SOL-Nav structured observation language corpora."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("solnav-pipeline")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
