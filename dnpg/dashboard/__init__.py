"""The live dashboard of a run (``dnpg dashboard``, ``dnpg run --dashboard``) and ``dnpg export tensorboard``."""
