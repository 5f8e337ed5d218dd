"""Writing and reading an experiment's output directory (``docs/output.md``).

:func:`write_experiment` is the whole atomic write: everything is built in a temporary directory
beside ``DIR`` (same parent, named ``.DIR.tmp-<random>``) and renamed into place at the end, so
an interrupted or failed run leaves any previous ``DIR`` untouched and no half-written one::

    DIR/summary.json   experiment, parameters and their hash, provenance, runs, claims, figures
    DIR/<run>.nc       one netCDF file per run with data (NETCDF3 64-bit offset, scipy engine)
    DIR/*.png          the figures

:func:`check_output_dir` is the check made before a run starts (so a conflict costs nothing):
an existing ``DIR`` holding a run with different parameters is only replaced with ``force``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import functools
import hashlib
import json
import math
import numbers
import os
import pathlib
import platform
import re
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from typing import Any

from .experiments.base import BadInput, Experiment, ExperimentResult, RunResult

__all__ = [
    "OutputError",
    "DiskFull",
    "disk_full_named",
    "SUMMARY",
    "parameters_hash",
    "provenance",
    "check_output_dir",
    "check_creatable",
    "write_experiment",
    "load_summary",
    "SCHEMA",
    "summary_schema",
    "summary_problem",
    "to_json",
    "DT_CHECK_THRESHOLD",
    "key_metric_values",
    "dt_check_block",
]

SUMMARY = "summary.json"
"""The file that marks a banach output directory."""

NETCDF_ENGINE = "scipy"
NETCDF_FORMAT = "NETCDF3_64BIT"

_RUN_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+=-]*")


class OutputError(RuntimeError):
    """An experiment produced output that breaks the contract (a bug: CLI exit status 3)."""


#: the OSErrors of a full disk: no space left, disk quota exceeded
DISK_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})


class DiskFull(OSError):
    """The output could not be written for want of space (ENOSPC, EDQUOT): CLI exit status 4,
    one line; nothing half-written, a previous output left as it was."""


@contextlib.contextmanager
def disk_full_named(what: str):
    """Turn a full-disk OSError inside the block into :class:`DiskFull` naming ``what``."""
    try:
        yield
    except OSError as e:
        if e.errno not in DISK_FULL or isinstance(e, DiskFull):
            raise
        raise DiskFull(
            e.errno,
            f"{what}: cannot write it: {os.strerror(e.errno)} "
            f"({errno.errorcode[e.errno]}); nothing was written, a previous one is "
            "left as it was",
        ) from e


# ------------------------------------------------------------------------------------- JSON
def to_json(value: Any, where: str = "value") -> Any:
    """``value`` as strict-JSON data: NaN/±inf -> None, numpy/jax scalars -> Python numbers.

    Dicts (string keys), lists/tuples, str, bool, None, numbers and 0-d or small arrays are
    accepted; anything else raises :class:`OutputError` naming ``where``.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        x = float(value)
        return x if math.isfinite(x) else None
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise OutputError(f"{where}: key {k!r} is not a string")
            out[k] = to_json(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        return [to_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "dtype") and hasattr(value, "tolist"):  # numpy / jax arrays and scalars
        kind = value.dtype.kind
        if kind == "b":
            return to_json(value.tolist(), where)
        if kind in "iuf":
            return to_json(value.tolist(), where)
    if isinstance(value, pathlib.PurePath):
        return str(value)
    raise OutputError(f"{where}: {type(value).__name__} {value!r} is not JSON data")


def _metric(value: Any, where: str) -> float | int | bool | None:
    out = to_json(value, where)
    if isinstance(out, list) and len(out) == 1 and not isinstance(out[0], list):
        out = out[0]
    if out is not None and not isinstance(out, (int, float)):
        raise OutputError(f"{where}: a metric must be a number, got {value!r}")
    return out


def _canonical(value: Any, where: str) -> Any:
    """Parameter values for hashing: floats through their shortest round-trip repr."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        x = float(value)
        if not math.isfinite(x):
            raise ValueError(f"parameter {where}={value!r}: not finite, cannot be hashed")
        return float(repr(x))
    if isinstance(value, dict):
        return {str(k): _canonical(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "tolist"):
        return _canonical(value.tolist(), where)
    raise TypeError(f"parameter {where}={value!r}: {type(value).__name__} cannot be hashed")


def parameters_hash(params: dict) -> str:
    """SHA-256 (hex) of the canonical JSON of ``params``.

    Canonical: keys sorted, compact separators (``","``, ``":"``), ASCII, floats through their
    shortest round-trip ``repr`` (so ``1e-3`` and ``0.001`` hash alike, ``20`` and ``20.0`` do
    not: resolved parameters already have their declared types).
    """
    canon = {str(k): _canonical(v, str(k)) for k, v in params.items()}
    text = json.dumps(
        canon, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return hashlib.sha256(text.encode("ascii")).hexdigest()


# ------------------------------------------------------------------------------------- provenance
def _git_commit() -> str | None:
    """The short commit of the checkout holding this source file, or None (never fails)."""
    try:
        here = pathlib.Path(__file__).resolve().parent
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        commit = out.stdout.strip()
        return commit if out.returncode == 0 and commit else None
    except Exception:
        return None


def provenance() -> dict:
    """Who/what/when produced a run: versions, git commit, x64, machine, XLA_FLAGS, start time
    (UTC)."""
    import jax
    import jaxlib

    from . import __version__

    try:
        x64 = bool(jax.config.read("jax_enable_x64"))
    except Exception:  # older/newer config API
        x64 = bool(getattr(jax.config, "jax_enable_x64", False))
    return {
        "banach": __version__,
        "git": _git_commit(),
        "jax": jax.__version__,
        "jaxlib": getattr(jaxlib, "__version__", None) or _dist_version("jaxlib"),
        "x64": x64,
        "python": platform.python_version(),
        "machine": f"{platform.platform()}, {os.cpu_count()} CPUs",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


_make_provenance = provenance


def _dist_version(name: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


# ------------------------------------------------------------------------------------- checks
def _paths(outdir: os.PathLike | str) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(os.fspath(outdir)))


def _read_summary(path: pathlib.Path) -> dict | None:
    try:
        with open(path / SUMMARY, encoding="utf-8") as f:
            summary = json.load(f)
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


def check_output_dir(
    outdir: os.PathLike | str,
    params_hash: str,
    force: bool,
    *,
    experiment: str | None = None,
) -> None:
    """Raise :class:`BadInput` if ``outdir`` cannot (or must not) receive this run.

    - ``outdir`` exists and is not a directory; or it is (or contains) the current directory or
      a git checkout: never replaced, even with ``force``;
    - without ``force``: ``outdir`` holds a banach run (``summary.json``) with a different
      ``parameters_hash`` (or, when ``experiment`` is given, of a different experiment); or it is
      a non-empty directory without ``summary.json`` (not a banach output directory);
    - the parent cannot be created or is not writable (the path is named).

    The same parameters are replaced silently. Nothing is left behind (whether the parent takes
    a new directory is tried with an empty one, removed at once).
    """
    out = _paths(outdir)
    shown = os.fspath(outdir)
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise BadInput(f"output directory {shown}: exists and is not a directory")
        cwd = pathlib.Path(os.path.abspath(os.getcwd()))
        if out == cwd or out in cwd.parents or (out / ".git").exists():
            raise BadInput(
                f"output directory {shown}: refusing to replace the current directory, one of "
                "its parents or a git checkout; choose another --out"
            )
        if not force:
            summary = _read_summary(out)
            if summary is None:
                if any(out.iterdir()):
                    raise BadInput(
                        f"output directory {shown}: exists and is not a banach output directory "
                        f"(no readable {SUMMARY}); choose another --out or pass --force to "
                        "replace it"
                    )
            else:
                old_exp = summary.get("experiment")
                old_hash = summary.get("parameters_hash")
                if experiment is not None and old_exp != experiment:
                    raise BadInput(
                        f"output directory {shown}: holds a run of experiment {old_exp!r}, not "
                        f"{experiment!r}; choose another --out or pass --force to replace it"
                    )
                if old_hash != params_hash:
                    raise BadInput(
                        f"output directory {shown}: holds a run with different parameters "
                        f"(parameters_hash {str(old_hash)[:12]}… != {params_hash[:12]}…); "
                        "choose another --out or pass --force to replace it"
                    )
    check_creatable(out, f"output directory {shown}")


def check_creatable(path: os.PathLike | str, label: str) -> None:
    """Raise :class:`BadInput` (``"<label>: ..."``) unless the nearest existing ancestor of
    ``path`` is a writable directory, i.e. ``path`` (or anything below it) can be created."""
    parent = _paths(path).parent
    while not parent.exists():
        if parent.is_symlink():  # dangling link
            raise BadInput(f"{label}: cannot create {parent} (a broken link)")
        parent = parent.parent
    if not parent.is_dir():
        raise BadInput(f"{label}: cannot create it, {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BadInput(f"{label}: cannot create it, {parent} is not writable")
    # os.access answers for the permission bits only (always yes for root); a read-only or
    # special file system (/proc, a full disk) says no only when asked: try it
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".banach-probe-", dir=parent))
    except OSError as e:
        raise BadInput(
            f"{label}: cannot create it in {parent}: {os.strerror(e.errno or 0)}"
        ) from None


# ------------------------------------------------------------------------------------- writing
def _check_units(ds: Any, run: str) -> None:
    missing = [
        str(name)
        for name, var in list(ds.data_vars.items()) + list(ds.coords.items())
        if "units" not in var.attrs and "units" not in var.encoding
    ]
    if missing:
        raise OutputError(
            f"run {run!r}: variable(s) {', '.join(missing)} carry no 'units' attribute "
            "(every variable in a .nc file must; use units='1' for dimensionless)"
        )


def _run_entry(name: str, run: RunResult, file: str | None) -> dict:
    if not isinstance(run, RunResult):
        raise OutputError(f"run {name!r}: expected a RunResult, got {type(run).__name__}")
    if run.status not in ("ok", "diverged"):
        raise OutputError(f"run {name!r}: status={run.status!r} must be 'ok' or 'diverged'")
    if run.diverged_at is not None and not isinstance(run.diverged_at, dict):
        raise OutputError(f"run {name!r}: diverged_at must be a dict or None")
    metrics = {}
    for k, v in (run.metrics or {}).items():
        if not isinstance(k, str):
            raise OutputError(f"run {name!r}: metric name {k!r} is not a string")
        metrics[k] = _metric(v, f"runs.{name}.metrics.{k}")
    return {
        "status": run.status,
        "diverged_at": to_json(run.diverged_at, f"runs.{name}.diverged_at"),
        "metrics": metrics,
        "file": file,
    }


def _figures(figs: Any, tmp: pathlib.Path, experiment: str) -> list[dict]:
    if not isinstance(figs, (list, tuple)):
        raise OutputError(f"{experiment}.figures() must return a list, got {type(figs).__name__}")
    out = []
    for i, fig in enumerate(figs):
        if not isinstance(fig, dict) or not {"file", "thesis_figure", "caption"} <= set(fig):
            raise OutputError(
                f"{experiment}.figures()[{i}] must be a dict with file, thesis_figure, caption"
            )
        file = os.fspath(fig["file"])
        path = pathlib.Path(file)
        if path.is_absolute():  # the experiment may return tmp/<file>
            try:
                file = os.fspath(path.relative_to(tmp))
            except ValueError:
                raise OutputError(f"{experiment}: figure {file} is not inside the output directory")
        if not (tmp / file).is_file():
            raise OutputError(f"{experiment}: figure {file!r} is listed but was not written")
        out.append(to_json({**fig, "file": file}, f"figures[{i}]"))
    return out


def _claims(claims: Any, experiment: str) -> list[dict]:
    if not isinstance(claims, (list, tuple)):
        raise OutputError(f"{experiment}.claims() must return a list, got {type(claims).__name__}")
    seen = set()
    out = []
    for i, c in enumerate(claims):
        if not isinstance(c, dict) or "id" not in c or "holds" not in c:
            raise OutputError(f"{experiment}.claims()[{i}] is not a claim (use experiments.claim)")
        if c["id"] in seen:
            raise OutputError(f"{experiment}: two claims have the id {c['id']!r}")
        if c["holds"] not in (True, False, None):
            raise OutputError(f"{experiment}: claim {c['id']!r} has holds={c['holds']!r}")
        seen.add(c["id"])
        out.append(to_json(c, f"claims[{i}]"))
    return out


def _build(
    tmp: pathlib.Path,
    experiment: Experiment,
    params: dict,
    quick: bool,
    result: ExperimentResult,
    dt_check: dict | None,
    prov: dict,
) -> dict:
    if not isinstance(result, ExperimentResult):
        raise OutputError(
            f"{experiment.name}.run() must return an ExperimentResult, got {type(result).__name__}"
        )
    runs = {}
    for name, run in result.runs.items():
        if not isinstance(name, str) or not _RUN_NAME.fullmatch(name) or name == "summary":
            raise OutputError(f"{experiment.name}: run name {name!r} is not a usable file name")
        file = None
        if getattr(run, "data", None) is not None:
            ds = run.data
            _check_units(ds, name)
            file = f"{name}.nc"
            ds = ds.copy()
            ds.attrs = {
                **ds.attrs,
                "banach_experiment": experiment.name,
                "banach_run": name,
                "banach_version": str(prov.get("banach")),
            }
            ds.to_netcdf(tmp / file, engine=NETCDF_ENGINE, format=NETCDF_FORMAT)
        runs[name] = _run_entry(name, run, file)

    figures = _figures(experiment.figures(result, params, tmp), tmp, experiment.name)
    claims = _claims(experiment.claims(result, params), experiment.name)

    summary = {
        "experiment": experiment.name,
        "thesis_section": experiment.thesis_section,
        "thesis_figures": list(experiment.thesis_figures),
        "quick": bool(quick),
        "parameters": to_json(params, "parameters"),
        "parameter_units": {
            p.name: p.unit for p in experiment.params if p.unit and p.name in params
        },
        "parameters_hash": parameters_hash(params),
        "provenance": to_json(prov, "provenance"),
        "runs": runs,
        "key_metrics": list(experiment.key_metrics),
        "claims": claims,
        "figures": figures,
        "timing": {
            "compile_s": _metric(result.compile_s, "timing.compile_s"),
            "run_s": _metric(result.run_s, "timing.run_s"),
        },
        "dt_check": to_json(dt_check, "dt_check"),
        "cohort": to_json(result.cohort, "cohort"),
    }
    text = json.dumps(summary, indent=2, allow_nan=False, ensure_ascii=False)
    with open(tmp / SUMMARY, "w", encoding="utf-8") as f:
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())
    return summary


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _replace(tmp: pathlib.Path, out: pathlib.Path) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` is renamed away first, then deleted."""
    old = None
    if out.exists():
        old = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        old.rmdir()
        os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        if old is not None and not out.exists():
            os.rename(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_experiment(
    outdir: os.PathLike | str,
    experiment: Experiment,
    params: dict,
    quick: bool,
    result: ExperimentResult,
    *,
    force: bool,
    dt_check: dict | None = None,
    provenance: dict | None = None,
    before_replace: Callable[[], None] | None = None,
) -> dict:
    """Write ``outdir`` atomically: ``<run>.nc`` files, figures, ``summary.json``; return the
    summary.

    Everything is written into a temporary directory beside ``outdir`` (same parent, name
    ``"." + outdir.name + ".tmp-<random>"``), then an existing ``outdir`` is renamed away, the
    temporary directory renamed into place and the old one deleted. On any exception (or
    ``KeyboardInterrupt``) the temporary directory is removed and the old ``outdir`` is left as
    it was. ``outdir`` is checked again with :func:`check_output_dir` first. ``provenance``
    defaults to :func:`provenance` now; pass the one taken when the run started.
    ``before_replace`` is called when everything is written, just before the rename; an exception
    from it cancels the write (the CLI checks there for a signal whose exception was lost).
    """
    out = _paths(outdir)
    h = parameters_hash(params)
    check_output_dir(outdir, h, force, experiment=experiment.name)
    prov = provenance if provenance is not None else _make_provenance()
    with disk_full_named(f"output directory {os.fspath(outdir)}"):
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
        try:
            os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700; DIR gets the usual mode
            summary = _build(tmp, experiment, params, quick, result, dt_check, prov)
            if before_replace is not None:
                before_replace()
            _replace(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return summary


SCHEMA = "summary.schema.json"
"""The JSON Schema of ``summary.json`` (draft 2020-12), shipped in the package."""


@functools.cache
def summary_schema() -> dict:
    """The JSON Schema of ``summary.json`` (``src/banach/summary.schema.json``)."""
    from importlib.resources import files

    return json.loads(files("banach").joinpath(SCHEMA).read_text(encoding="utf-8"))


def summary_problem(data: Any) -> str | None:
    """Why ``data`` is not a ``summary.json`` of docs/output.md (its schema, checked with
    ``jsonschema``): where and what, in one line; None when it is one."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(summary_schema())
    error = jsonschema.exceptions.best_match(validator.iter_errors(data))
    if error is None:
        return None
    where = "".join(
        f"[{p}]" if isinstance(p, int) else f".{p}" for p in error.absolute_path
    ).lstrip(".")
    message = error.message if len(error.message) <= 160 else error.message[:150] + " …"
    return f"{where or 'the top level'}: {message}"


def load_summary(outdir: os.PathLike | str) -> dict:
    """The ``summary.json`` of an output directory (:class:`BadInput` if there is none)."""
    path = _paths(outdir) / SUMMARY
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise BadInput(
            f"{os.fspath(outdir)}: no {SUMMARY} (not a banach output directory)"
        ) from None
    except ValueError as e:
        raise BadInput(f"{path}: not valid JSON ({e})") from None


# ------------------------------------------------------------------------------------- Δt/2 check
DT_CHECK_THRESHOLD = 0.05
"""A key metric whose relative change at Δt/2 exceeds this is flagged (the reliability check of
thesis §1.3: 5 %)."""


def _snake(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")


def key_metric_values(runs: dict, key_metrics) -> dict[str, dict[str, float | None]]:
    """``{key metric: {run: value}}`` for the runs (``RunResult`` s or ``summary.json`` entries).

    A key metric is a metric name (every run that has it) or ``<metric>_<run in snake_case>``
    (``rms_opt_classic_under`` = metric ``rms_opt`` of run ``classic-under``). Non-finite
    values are None. A key metric found nowhere maps to ``{}``.
    """
    out: dict[str, dict[str, float | None]] = {}
    for key in key_metrics:
        found: dict[str, float | None] = {}
        for run, entry in runs.items():
            metrics = entry["metrics"] if isinstance(entry, dict) else (entry.metrics or {})
            if key in metrics:
                found[run] = _finite(metrics[key])
                continue
            suffix = "_" + _snake(run)
            if key.endswith(suffix) and key[: -len(suffix)] in metrics:
                found[run] = _finite(metrics[key[: -len(suffix)]])
        out[key] = found
    return out


def _finite(value: Any) -> float | None:
    try:
        x = to_json(value)
    except OutputError:
        return None
    if isinstance(x, list) and len(x) == 1:
        x = x[0]
    if not isinstance(x, (int, float)):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def dt_check_block(
    experiment: Experiment,
    params: dict,
    half_params: dict,
    runs: dict,
    half_runs: dict,
    *,
    threshold: float = DT_CHECK_THRESHOLD,
) -> dict:
    """The ``dt_check`` block of ``summary.json``: the Δt/2 run against the run at Δt.

    For each key metric the largest relative change |m(Δt/2) − m(Δt)| / |m(Δt)| over the runs
    that have it (``max_rel_change``, with the run and both values in ``values``). A key metric
    is ``flagged`` when that change exceeds ``threshold`` or when it cannot be compared (found in
    no run, non-finite in one of the two runs only, or zero at Δt and not at Δt/2): ``notes``
    says why. Values non-finite in both runs (a run that diverges either way) are skipped.
    A run that diverged at either step is left out of the comparison (its metrics measure the
    divergence, not the step): ``left_out`` says which and where; a key metric that only such
    runs have cannot be compared. ``changed`` lists the parameters the check changed,
    ``{key: [at Δt, at Δt/2]}``.
    """
    left_out = {}
    for run in runs:
        at = [
            label
            for label, rs in (("dt", runs), ("dt/2", half_runs))
            if run in rs and _status(rs[run]) == "diverged"
        ]
        if at:
            left_out[run] = "diverged at " + " and at ".join(at)
    every = key_metric_values(runs, experiment.key_metrics)
    base = key_metric_values(
        {k: v for k, v in runs.items() if k not in left_out}, experiment.key_metrics
    )
    half = key_metric_values(
        {k: v for k, v in half_runs.items() if k not in left_out}, experiment.key_metrics
    )
    max_rel: dict[str, float | None] = {}
    values: dict[str, dict] = {}
    notes: dict[str, str] = {}
    flagged: list[str] = []
    for key in experiment.key_metrics:
        worst: tuple[float, str] | None = None
        problem = None
        for run, a in base[key].items():
            b = half.get(key, {}).get(run)
            if a is None and b is None:
                continue
            if a is None or b is None or (a == 0 and b != 0):
                problem = problem or (f"run {run}: {a!r} at dt, {b!r} at dt/2 (not comparable)")
                continue
            rel = 0.0 if a == b else abs(b - a) / abs(a)
            if worst is None or rel > worst[0]:
                worst = (rel, run)
        if not base[key]:
            problem = (
                "only runs that diverged have this metric (left out)"
                if every[key]
                else "no run has this metric"
            )
        if worst is not None:
            max_rel[key] = worst[0]
            run = worst[1]
            values[key] = {"run": run, "dt": base[key][run], "dt_half": half[key].get(run)}
        else:
            max_rel[key] = None
            problem = problem or "non-finite in every run at both steps"
        if problem is not None:
            notes[key] = problem
        if problem is not None or (worst is not None and worst[0] > threshold):
            flagged.append(key)
    changed = {k: [params[k], half_params[k]] for k in params if params[k] != half_params.get(k)}
    return {
        "dt": experiment.step_size(half_params),
        "dt_base": experiment.step_size(params),
        "max_rel_change": max_rel,
        "threshold": float(threshold),
        "flagged": flagged,
        "values": values,
        "changed": to_json(changed, "dt_check.changed"),
        "notes": notes,
        "left_out": left_out,
    }


def _status(entry: Any) -> str:
    return entry["status"] if isinstance(entry, dict) else entry.status
