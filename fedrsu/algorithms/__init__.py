"""FL algorithms, one small file each; importing this package registers them all.

``python -m fedrsu.algorithms`` lists every algorithm with its hyperparameters.
"""
import importlib
import pkgutil

for _mod in pkgutil.iter_modules(__path__):
    if not _mod.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_mod.name}")
