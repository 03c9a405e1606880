"""tb3nav: TorchRL experiment platform for TurtleBot3 LIDAR navigation.

Sub-packages: ``tb3nav.envs`` (simulators and the TorchRL env), ``tb3nav.modules`` (networks and losses),
``tb3nav.platform`` (the training loop, logging, checkpoints), ``tb3nav.recipes`` (Hydra entry points),
``tb3nav.conf`` (the Hydra config tree, as package data).
"""

from pathlib import Path as _Path

__version__ = "0.1.0"

# In an editable install (``pip install -e .``) setuptools' finder maps ``tb3nav.<x>`` to the checkout's folders but
# cannot resolve a namespace sub-package under a regular package, and ``platform/`` must stay without __init__.py
# (it would shadow the standard library's ``platform``). Adding the checkout root to this package's path lets
# ``tb3nav.platform`` resolve to ``<checkout>/platform``. In a wheel install this file is not in a checkout and the
# path is left alone.
_checkout = _Path(__file__).resolve().parent.parent
if (_checkout / "pyproject.toml").is_file() and (_checkout / "tb3nav_pkg" / "__init__.py").resolve() == _Path(
    __file__
).resolve():
    __path__.append(str(_checkout))  # noqa: F821 - __path__ is defined for packages
