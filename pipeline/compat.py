"""Python-version shims (the package supports 3.10, whose standard library lacks ``tomllib``)."""

import sys

if sys.version_info >= (3, 11):
    import tomllib
else:  # the same parser, published as a package
    import tomli as tomllib

__all__ = ["tomllib"]
