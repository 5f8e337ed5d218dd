"""The thesis experiments (SPEC §6) and their registry.

Each built-in experiment is a module ``banach.experiments.<module>`` that defines
``EXPERIMENT = <an Experiment instance>``; :data:`BUILTIN` lists those modules. They are imported
lazily, by :func:`registry`, so that ``import banach.experiments`` stays cheap and a module that
is not written yet is simply absent (only when the module file itself does not exist: any other
import error propagates).

More experiments come from :func:`register` (in-process) or from the environment variable
``BANACH_EXTRA_EXPERIMENTS``: a comma-separated list of importable module paths, each defining
``EXPERIMENT`` (``BANACH_EXTRA_EXPERIMENTS=my_lab.my_experiment banach run my-experiment``). The
test suite uses it to drive the real command line with a dummy experiment.
"""

from __future__ import annotations

import importlib
import os
import re

from .base import (
    BadInput as BadInput,
    Experiment as Experiment,
    ExperimentResult as ExperimentResult,
    NullProgress as NullProgress,
    Param as Param,
    Progress as Progress,
    RunResult as RunResult,
    claim as claim,
)

__all__ = [
    "BUILTIN",
    "EXTRA_ENV",
    "registry",
    "register",
    "unregister",
    "in_process_only",
    "get",
    "BadInput",
    "Experiment",
    "ExperimentResult",
    "NullProgress",
    "Param",
    "Progress",
    "RunResult",
    "claim",
]

BUILTIN: tuple[str, ...] = (
    "lti_rhc", "t1dm_rhc", "vdp_fpi_rhc", "duffing_fpi_rhc", "vdp_sigma_rhc", "coupled_vdp_rhc",
    "ik_8axis", "ik_compare", "ik_2dof_jacobian_free",
)
"""Module names under ``banach.experiments``, each defining ``EXPERIMENT``."""

EXTRA_ENV = "BANACH_EXTRA_EXPERIMENTS"
"""Environment variable naming extra experiment modules (comma-separated import paths)."""

_registered: dict[str, Experiment] = {}


def _from_module(module_name: str) -> Experiment:
    module = importlib.import_module(module_name)
    try:
        experiment = module.EXPERIMENT
    except AttributeError:
        raise TypeError(f"experiment module {module_name} defines no EXPERIMENT") from None
    if not isinstance(experiment, Experiment):
        raise TypeError(
            f"{module_name}.EXPERIMENT is a {type(experiment).__name__}, not an Experiment"
        )
    experiment.check_definition()
    return experiment


def _add(out: dict[str, Experiment], experiment: Experiment, source: str) -> None:
    other = out.get(experiment.name)
    if other is not None and other is not experiment:
        raise ValueError(f"two experiments are named {experiment.name!r} (the second from {source})")
    out[experiment.name] = experiment


def _builtin(module: str) -> Experiment | None:
    full = f"{__name__}.{module}"
    try:
        return _from_module(full)
    except ModuleNotFoundError as e:
        if e.name == full:  # not written yet
            return None
        raise


def _extras() -> list[Experiment]:
    out = []
    for module in os.environ.get(EXTRA_ENV, "").split(","):
        module = module.strip()
        if not module:
            continue
        try:
            out.append(_from_module(module))
        except ModuleNotFoundError as e:
            if e.name == module:
                raise BadInput(
                    f"{EXTRA_ENV}={os.environ[EXTRA_ENV]!r}: cannot import module {module!r} "
                    "(expected comma-separated importable module paths)"
                ) from None
            raise
    return out


def registry() -> dict[str, Experiment]:
    """Every available experiment by name: built-ins, ``BANACH_EXTRA_EXPERIMENTS``, registered."""
    out: dict[str, Experiment] = {}
    for module in BUILTIN:
        experiment = _builtin(module)
        if experiment is not None:
            _add(out, experiment, f"{__name__}.{module}")
    for experiment in _extras():
        _add(out, experiment, f"{EXTRA_ENV}")
    for experiment in _registered.values():
        _add(out, experiment, "register()")
    return out


def register(experiment: Experiment) -> None:
    """Make ``experiment`` available to :func:`registry`, :func:`get` and the CLI (this process)."""
    if not isinstance(experiment, Experiment):
        raise TypeError(f"register() takes an Experiment, not {type(experiment).__name__}")
    experiment.check_definition()
    other = _registered.get(experiment.name)
    if other is not None and other is not experiment:
        raise ValueError(f"an experiment named {experiment.name!r} is already registered")
    _registered[experiment.name] = experiment


def unregister(name: str) -> None:
    """Remove an experiment added with :func:`register` (no error if there is none)."""
    _registered.pop(name, None)


def in_process_only() -> frozenset[str]:
    """Names added with :func:`register`: another process (a ``banach run`` child of
    ``banach reproduce --jobs``) cannot see them, unlike built-in and ``BANACH_EXTRA_EXPERIMENTS``
    ones."""
    return frozenset(_registered)


def get(name: str) -> Experiment:
    """The experiment called ``name``; :class:`BadInput` listing the available ones otherwise.

    Only what is needed is imported: registered and extra experiments first, then the built-in
    module named like the experiment (``lti-rhc`` -> ``lti_rhc``); the full :func:`registry`
    only for a name found nowhere else (to list the available ones).
    """
    if name in _registered:
        return _registered[name]
    for experiment in _extras():
        if experiment.name == name:
            return experiment
    module = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if module in BUILTIN:
        experiment = _builtin(module)
        if experiment is not None and experiment.name == name:
            return experiment
    experiments = registry()
    try:
        return experiments[name]
    except KeyError:
        raise BadInput(
            f"unknown experiment {name!r}: available: {', '.join(sorted(experiments)) or '(none)'}"
        ) from None
