"""tb3nav: TorchRL experiment platform for TurtleBot3 LIDAR navigation.

Sub-packages: ``tb3nav.envs`` (simulators and the TorchRL env), ``tb3nav.modules`` (networks and losses),
``tb3nav.platform`` (the training loop, logging, checkpoints), ``tb3nav.recipes`` (Hydra entry points),
``tb3nav.conf`` (the Hydra config tree, as package data).
"""

__version__ = "0.1.0"
