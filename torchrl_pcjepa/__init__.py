"""torchrl-pcjepa: JEPA world models over raycast point clouds, as TorchRL components."""

import envs  # noqa: F401  (first: it picks MuJoCo's GL backend before anything imports mujoco)

from torchrl_pcjepa.env import ENV_NAMES, PointCloudEnv, make_env
from torchrl_pcjepa.sensor import SENTINEL, RangeSensor
from torchrl_pcjepa.transforms import RangeNoise, ReturnDropout

__all__ = ["ENV_NAMES", "PointCloudEnv", "make_env", "RangeSensor", "SENTINEL", "RangeNoise",
           "ReturnDropout"]
