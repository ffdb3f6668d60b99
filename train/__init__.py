"""The SOL-Nav policy trainer: a pretrained text encoder + LoRA + one classification head per chunk step.

``train.run`` is the ``pipeline run train`` stage; the network it trains and the inference API
(``solnav.Policy``) live in the core, :mod:`solnav.pipeline.policy`, which eval loads them from.
Importing this package loads no torch; the submodules do.
"""
