"""The versions of the packages a result was made with, recorded beside it."""

from __future__ import annotations

from importlib import metadata

__all__ = ["RECORDED_PACKAGES", "package_versions"]

# What a world model's training, a planner's evaluation and a dataset's simulation depend on.
RECORDED_PACKAGES = ("torch", "torchrl", "tensordict", "mujoco", "ogbench", "pymunk", "numpy")


def package_versions() -> dict[str, str | None]:
    """``{package: version}`` of the installed :data:`RECORDED_PACKAGES` (None: not installed).

    Examples:
        >>> v = package_versions()
        >>> sorted(v) == sorted(RECORDED_PACKAGES) and v["numpy"] is not None
        True
    """
    found = {}
    for name in RECORDED_PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found
