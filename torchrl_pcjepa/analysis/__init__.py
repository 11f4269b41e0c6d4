"""Why a model plans or fails: latent probes, attention rollout, paired statistics (paper App. D–E).

Each module backs one ``pcjepa`` command: :mod:`~torchrl_pcjepa.analysis.probe` (``pcjepa probe``),
:mod:`~torchrl_pcjepa.analysis.attention` (``pcjepa attention``) and
:mod:`~torchrl_pcjepa.analysis.stats` (``pcjepa compare``). They are imported on use, since the
probes need torch and the statistics only scipy.
"""

MODEL_TITLES = {"point-lewm": "Point-LeWM", "point-delta-jepa": "Point-Delta-JEPA"}
