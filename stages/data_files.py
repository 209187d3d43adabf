"""Where opal's data files are: the object catalogue, the scenarios, the reference values and the
parameter profiles (``data/`` of the repository).

In a source checkout or an editable install (``make demo``, ``make test``) that is ``data/`` beside
the packages. An installed wheel (``pip install opal`` from a clone, a wheel or git) carries the same
files as the package ``opal_data`` (``pyproject.toml`` maps it to ``data/``), installed beside
``stages/`` and ``simulator/``. A folder counts only if it holds ``objects.toml``, so another
distribution's top-level ``data`` folder in site-packages is never taken for ours.
"""

from __future__ import annotations

from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]

DATA_DIR: Path = next((d for d in (_ROOT / "data", _ROOT / "opal_data") if (d / "objects.toml").is_file()),
                      _ROOT / "data")
"""The folder of the data files (see the module's docstring)."""
