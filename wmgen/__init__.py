"""wmgen: a latent generative world model for driving, after Popov et al. 2024.

Sub-packages: ``wmgen.sim`` (highway-env world, sensors, expert), ``wmgen.data``
(episode datasets on disk), ``wmgen.decoders``, ``wmgen.training``, ``wmgen.viewer``.
"""

__version__ = "0.1.0"
