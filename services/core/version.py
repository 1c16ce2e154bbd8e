"""Installed versions of distributions (``lubtwin --version``, the API's ``/version``)."""

import importlib.metadata


def package_version(name: str) -> str:
    """Installed version of a distribution, or 'unknown'."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"
