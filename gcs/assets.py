"""Where the shipped model files are: the one owner of every default that names one.

The repository keeps them in its top-level ``models/`` folder. The distribution ships the flying
files of that folder as the package ``mavnav_models`` (``pyproject.toml`` maps the name to the
folder: ``package-dir``), so ``pip install .`` (or a wheel) carries them, and an editable install
(``pip install -e .``, ``scripts/setup.sh``) points the same name at the checkout's folder. Either
way the files are found through the import system, wherever the code was installed::

    shipped_policy()       # mavnav_models/policy/dppo.pt: the D-PPO policy gcs fly flies
    shipped_student()      # mavnav_models/student/student.safetensors: the student depth network
    shipped_error_model()  # mavnav_models/student/error_model.json: its estimator-error model
    shipped_metric_student()  # mavnav_models/student/metric.safetensors: the metric student

Only when no ``mavnav_models`` is importable at all (the code run from a checkout whose editable
install predates the mapping, or with the checkout on ``PYTHONPATH``) are the files taken from
the ``models/`` folder beside the packages. Nothing here checks that a file exists: the loaders
do, at start, naming the path and what they expected there.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
from pathlib import Path

#: The installed name of the repository's ``models/`` folder (pyproject.toml: package-dir).
PACKAGE = "mavnav_models"
#: ``models/`` of the checkout this module sits in; used only when ``PACKAGE`` is not installed.
CHECKOUT_MODELS = Path(__file__).resolve().parent.parent / "models"


def shipped_policy() -> Path:
    """The shipped D-PPO policy (``models/policy/dppo.pt``)."""
    return _shipped("policy", "dppo.pt")


def shipped_student() -> Path:
    """The shipped student depth network (``models/student/student.safetensors``)."""
    return _shipped("student", "student.safetensors")


def shipped_metric_student() -> Path:
    """The shipped metric student (``models/student/metric.safetensors``): inverse depth in 1/m,
    for policies whose view needs metric depth (view contract version 2)."""
    return _shipped("student", "metric.safetensors")


def shipped_error_model() -> Path:
    """The shipped student's estimator-error model (``models/student/error_model.json``)."""
    return _shipped("student", "error_model.json")


def _shipped(folder: str, name: str) -> Path:
    # files() of the subfolder, not of PACKAGE itself: PACKAGE is a namespace package (models/ has
    # no __init__.py), and in an editable install its __path__ also holds setuptools' path-hook
    # placeholder, on which Python 3.11's files(PACKAGE) raises NotADirectoryError. The subfolder's
    # __path__ holds only real folders, in a wheel install and an editable one alike.
    try:
        found = importlib.resources.files(f"{PACKAGE}.{folder}") / name
    except ModuleNotFoundError:
        return _folder_without_package(folder) / name
    # On disk (a wheel or an editable install) this is a pathlib.Path already; a zipped install
    # would give a path that does not exist, and the loader then says so with the path.
    return found if isinstance(found, Path) else Path(str(found))


def _folder_without_package(folder: str) -> Path:
    spec = importlib.util.find_spec(PACKAGE)
    if spec is None:
        return CHECKOUT_MODELS / folder
    # PACKAGE is installed without this folder (a broken build): name where it belongs, so that the
    # loader's error points into the installation rather than at a checkout that is not there.
    roots = [Path(p) for p in spec.submodule_search_locations or () if Path(p).is_dir()]
    return (roots[0] if roots else CHECKOUT_MODELS) / folder
