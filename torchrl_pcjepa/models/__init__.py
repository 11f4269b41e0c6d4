"""World models: the point encoder, the predictor, both objectives, checkpoints."""

from torchrl_pcjepa.models.checkpoint import (CheckpointError, WorldModel, copy_world_model, load_world_model,
                                              save_world_model, world_model_kind)
from torchrl_pcjepa.models.config import MODEL_KINDS, PRESETS, SCENE_GEOMETRY, WorldModelConfig, preset
from torchrl_pcjepa.models.jepa import PointJEPA

__all__ = ["CheckpointError", "WorldModel", "copy_world_model", "load_world_model", "save_world_model",
           "world_model_kind", "MODEL_KINDS",
           "PRESETS", "SCENE_GEOMETRY", "WorldModelConfig", "preset", "PointJEPA"]
