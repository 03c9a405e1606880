"""The Hydra config tree of tb3nav, shipped as package data (``pkg://tb3nav.conf``).

A regular package (with this ``__init__.py``) so that ``importlib.resources`` and Hydra's ``pkg://`` search path
resolve it the same way from an editable checkout and from an installed wheel.
"""
