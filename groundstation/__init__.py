"""Crazyflie ground station: CLI, configuration, per-drone pipeline, scheduler and views.

Installed, the product card's folders ``control/``, ``planning/``, ``replay/`` and ``drivers/`` are
subpackages of this one (``groundstation.control``, ...): no top-level name of another project is
taken (python-control installs ``control``). In a source checkout they sit beside this folder; the
package path then also covers the checkout's top, so that a checkout imports the same names without
being installed (a copy of the tree on PYTHONPATH, as the mutation runs and before/after comparisons
use). Names inside this folder come first; the checkout's top adds only the four product folders
and the shipped configs/ (tests/ and docs/ hold no package).
"""

from pathlib import Path as _Path

__version__ = "0.1.0"

_CHECKOUT_TOP = _Path(__file__).resolve().parent.parent
if not (_Path(__file__).resolve().parent / "control").is_dir() and all(
    (_CHECKOUT_TOP / name / "__init__.py").is_file() for name in ("control", "planning", "replay", "drivers")
):
    __path__.append(str(_CHECKOUT_TOP))
