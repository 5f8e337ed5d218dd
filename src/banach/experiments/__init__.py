"""The thesis experiments (Chapters 2–4) and their registry.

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

import hashlib
import importlib
import os
import pathlib
import pprint
import re
from dataclasses import dataclass, fields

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
    "catalog",
    "describe",
    "write_catalog",
    "ExperimentInfo",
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
    "lti_rhc",
    "t1dm_rhc",
    "vdp_fpi_rhc",
    "duffing_fpi_rhc",
    "vdp_sigma_rhc",
    "coupled_vdp_rhc",
    "ik_8axis",
    "ik_compare",
    "ik_2dof_jacobian_free",
    "ik_map",
    "rfpt_map",
    "rfpt_tune",
    "t1dm_simglucose",
    "t1dm_map",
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
        raise ValueError(
            f"two experiments are named {experiment.name!r} (the second from {source})"
        )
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


def _find(name: str, builtin):
    """``name`` among the registered and extra experiments, then the built-in module named like
    it (``lti-rhc`` -> ``lti_rhc``, loaded by ``builtin(module)``); None if in none of them."""
    if name in _registered:
        return _registered[name]
    for experiment in _extras():
        if experiment.name == name:
            return experiment
    module = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if module in BUILTIN:
        found = builtin(module)
        if found is not None and found.name == name:
            return found
    return None


def get(name: str) -> Experiment:
    """The experiment called ``name``; :class:`BadInput` listing the available ones otherwise.

    Only what is needed is imported: registered and extra experiments first, then the built-in
    module named like the experiment (``lti-rhc`` -> ``lti_rhc``); the full :func:`registry`
    only for a name found nowhere else (to list the available ones).
    """
    experiment = _find(name, _builtin)
    if experiment is not None:
        return experiment
    experiments = registry()
    try:
        return experiments[name]
    except KeyError:
        raise BadInput(
            f"unknown experiment {name!r}: available: {', '.join(sorted(experiments)) or '(none)'}"
        ) from None


# ------------------------------------------------------------------------------ the catalogue
#: what `banach list`, `banach run NAME --help` and `banach report` need of an experiment
_INFO = (
    "name",
    "thesis_section",
    "thesis_figures",
    "summary",
    "quick_note",
    "key_metrics",
    "decisions",
    "typical_seconds",
)
_CATALOG_MODULE = pathlib.Path(__file__).with_name("_catalog.py")


@dataclass(frozen=True)
class ExperimentInfo:
    """A built-in experiment as `banach list` and `banach run NAME --help` show it, read from
    ``banach/experiments/_catalog.py`` (plain data, generated from the modules by
    :func:`write_catalog`) without importing the module — nor JAX."""

    name: str
    thesis_section: str
    thesis_figures: tuple[str, ...]
    summary: str
    quick_note: str
    key_metrics: tuple[str, ...]
    decisions: tuple[str, ...]
    typical_seconds: float | None
    params: tuple[Param, ...]

    def param(self, key: str) -> Param | None:
        return next((p for p in self.params if p.name == key), None)


def _source_hash(module: str) -> str:
    path = pathlib.Path(__file__).with_name(f"{module}.py")
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def _catalog_entry(module: str, experiment: Experiment) -> dict:
    """The plain data of a built-in experiment (:data:`_INFO`, its params), and its source's
    hash."""

    def plain(v):
        return tuple(plain(x) for x in v) if isinstance(v, (tuple, list)) else v

    entry = {k: plain(getattr(experiment, k)) for k in _INFO}
    entry["params"] = tuple(
        {f.name: plain(getattr(p, f.name)) for f in fields(Param)} for p in experiment.params
    )
    entry["source_sha256"] = _source_hash(module)
    return entry


def catalog_data() -> dict[str, dict]:
    """``{module: entry}`` of every built-in module, from the modules themselves (imports them)."""
    return {m: _catalog_entry(m, e) for m in BUILTIN if (e := _builtin(m)) is not None}


def write_catalog() -> pathlib.Path:
    """Regenerate ``_catalog.py`` from the built-in modules (after changing an experiment's
    name, summary, section, figures, metrics or parameters; a test says when it is stale):
    ``python -c "import banach.experiments as e; e.write_catalog()"``."""
    text = (
        '"""Generated by ``banach.experiments.write_catalog()`` from the built-in experiment '
        "modules:\n"
        "what `banach list` and `banach run NAME --help` show, without importing them (or JAX).\n"
        'Do not edit; regenerate."""\n\n'
        f"CATALOG = {pprint.pformat(catalog_data(), width=100, sort_dicts=False)}\n"
    )
    _CATALOG_MODULE.write_text(text, encoding="utf-8")
    return _CATALOG_MODULE


def _info(module: str) -> ExperimentInfo | Experiment | None:
    """The catalogue's entry of a built-in module, or the imported experiment when the module's
    source differs from the one the catalogue was made from (edited since) or is not in it."""
    from ._catalog import CATALOG

    entry = CATALOG.get(module)
    if entry is None or entry["source_sha256"] != _source_hash(module):
        return _builtin(module)
    data = {k: v for k, v in entry.items() if k not in ("params", "source_sha256")}
    return ExperimentInfo(**data, params=tuple(Param(**p) for p in entry["params"]))


def catalog() -> dict[str, ExperimentInfo | Experiment]:
    """Like :func:`registry`, for showing: built-ins from the catalogue (not imported), the
    extra and registered experiments themselves."""
    out: dict = {}
    for module in BUILTIN:
        info = _info(module)
        if info is not None:
            out[info.name] = info
    for experiment in [*_extras(), *_registered.values()]:
        _add(out, experiment, "catalog()")
    return out


def describe(name: str) -> ExperimentInfo | Experiment:
    """:func:`get` for showing: a built-in experiment from the catalogue, without importing it."""
    return _find(name, _info) or get(name)
