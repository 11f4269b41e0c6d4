"""Benchmark scenes: simulators and the MuJoCo geometry a range sensor sees (numpy, pymunk, MuJoCo).

No torch here: everything in this package can be used without the learning stack.
"""

import os

# Headless machines render simulator views in software (OSMesa): EGL contexts of two different
# models in one process crash Mesa's driver. A desktop keeps MuJoCo's own default.
if "DISPLAY" not in os.environ:
    os.environ.setdefault("MUJOCO_GL", "osmesa")

# numba's kernels and torch each bring an OpenMP runtime; with both spinning while they wait, each
# starves the other on a small machine (a paper-size CEM iteration ran 4× slower).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from envs.scene import Mount, Scene, oblique_mount  # noqa: E402

__all__ = ["Mount", "Scene", "oblique_mount", "SCENES", "make_scene"]


def _tworoom():
    from envs.tworoom import TwoRoom
    return TwoRoom


def _pusht():
    from envs.pusht import PushT
    return PushT


def _reacher():
    from envs.reacher import Reacher3D
    return Reacher3D


def _cube():
    from envs.cube import Cube
    return Cube


# Imported lazily: ogbench pulls in dm_control, which a Two-Room user should not pay for.
SCENES = {"tworoom": _tworoom, "pusht": _pusht, "reacher": _reacher, "cube": _cube}


def make_scene(name: str, **kwargs) -> Scene:
    """Build a scene by name.

    Examples:
        >>> make_scene("tworoom").state_dim
        2
    """
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; valid names: {', '.join(sorted(SCENES))}")
    return SCENES[name]()(**kwargs)
