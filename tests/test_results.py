"""Parameters, claims, the registry and the atomic output write (banach.experiments,
banach.results)."""

from __future__ import annotations

import hashlib
import importlib.abc
import json
import math
import os
import pathlib
import stat
import sys

import numpy as np
import pytest

import banach.experiments as experiments
from banach.experiments import (
    BadInput,
    Experiment,
    ExperimentResult,
    NullProgress,
    Param,
    RunResult,
    claim,
)
from banach.results import (
    OutputError,
    check_output_dir,
    load_summary,
    parameters_hash,
    provenance,
    write_experiment,
)


# ------------------------------------------------------------------------------ Param
def test_param_parse_types():
    assert Param("n", 20).parse("30") == 30
    assert Param("n", 20).parse("20.0") == 20 and isinstance(Param("n", 20).parse("20.0"), int)
    assert Param("n", 20).parse("1e4") == 10_000
    assert Param("x", 1.0).parse(" 1e-3 ") == 1e-3
    assert Param("x", 1.0).parse("2") == 2.0 and isinstance(Param("x", 1.0).parse("2"), float)
    flag = Param("b", True)
    assert [flag.parse(t) for t in ("true", "False", "1", "0", "yes", "off")] == [
        True,
        False,
        True,
        False,
        True,
        False,
    ]
    assert Param("s", "a", choices=("a", "b")).parse("b") == "b"


@pytest.mark.parametrize(
    "param, value, message",
    [
        (
            Param("dt", 1e-3, unit="s", low=0.0, low_inclusive=False),
            "abc",
            "parameter dt='abc': must be a number > 0 (in s)",
        ),
        (
            Param("dt", 1e-3, low=0.0, low_inclusive=False),
            "nan",
            "parameter dt=nan: must be a number > 0",
        ),
        (Param("dt", 1e-3), "-inf", "parameter dt=-inf: must be a finite number"),
        (
            Param("dt", 1e-3, low=0.0, low_inclusive=False),
            "-1",
            "parameter dt=-1.0: must be a number > 0",
        ),
        (
            Param("h", 20, low=1, high=10_000),
            "0",
            "parameter h=0: must be an integer in [1, 10000]",
        ),
        (
            Param("h", 20, low=1, high=10_000),
            "2.5",
            "parameter h=2.5: must be an integer in [1, 10000]",
        ),
        (Param("h", 20), "nan", "parameter h=nan: must be an integer"),
        (
            Param("B_c", 1.0, low=0.0, low_inclusive=False),
            "0",
            "parameter B_c=0.0: must be a number > 0",
        ),
        (
            Param("B_c", -1.0, exclude=(0.0,)),
            "0",
            "parameter B_c=0.0: must be a finite number other than 0",
        ),
        (
            Param("a", 0.5, low=0.0, high=1.0, high_inclusive=False),
            "1",
            "parameter a=1.0: must be a number in [0, 1)",
        ),
        (Param("a", 0.5, high=1.0), "2", "parameter a=2.0: must be a number <= 1"),
        (Param("s", "x", choices=("x", "y")), "z", "parameter s='z': must be one of 'x', 'y'"),
        (Param("b", False), "maybe", "parameter b='maybe': must be true or false"),
    ],
)
def test_param_rejects_with_one_line_message(param, value, message):
    with pytest.raises(BadInput) as e:
        param.parse(value)
    assert str(e.value) == message
    assert "\n" not in str(e.value)


HUGE = "9" * 400  # an integer of hundreds of digits: float() of it overflows


@pytest.mark.parametrize(
    "param, value, allowed",
    [
        (Param("h", 20, low=1, high=10_000), HUGE, "an integer in [1, 10000]"),
        (Param("h", 20, low=1, high=10_000), int(HUGE), "an integer in [1, 10000]"),
        (Param("n", 0, low=0), HUGE, "an integer >= 0"),
        (Param("n", 0, low=0), int(HUGE), "an integer >= 0"),
        (Param("n", 0, low=0), 2**63, "an integer >= 0 (a 64-bit integer)"),
        (Param("x", 1.0), int(HUGE), "a finite number"),
        (Param("x", 1.0), HUGE, "a finite number"),
        (Param("h", 20), "1" * 5000, "an integer"),  # beyond int()'s digit limit as well
    ],
)
def test_param_huge_integers_are_bad_input(param, value, allowed):
    with pytest.raises(BadInput) as e:
        param.validate(value)
    text = str(e.value)
    assert text.startswith(f"parameter {param.name}=") and f"must be {allowed}" in text
    assert len(text) < 150 and "\n" not in text  # the value abbreviated
    assert "characters)" in text or str(value) in text


def test_param_validate_typed_values():
    n = Param("n", 20, low=1)
    assert n.validate(np.int64(3)) == 3 and type(n.validate(np.int64(3))) is int
    assert n.validate(np.float64(4.0)) == 4
    x = Param("x", 1.0)
    assert type(x.validate(np.float32(0.5))) is float
    assert x.validate(np.array(2.5)) == 2.5
    for bad in (True, None, [1.0], "1,0", math.nan, math.inf):
        with pytest.raises(BadInput):
            x.validate(bad)
    with pytest.raises(BadInput):
        n.validate(False)  # a bool is not a count
    with pytest.raises(BadInput):
        Param("b", True).validate(1)
    with pytest.raises(BadInput):
        Param("s", "a").validate(3)


def test_param_definition_errors():
    with pytest.raises(ValueError, match="default is not allowed"):
        Param("dt", 0.0, low=0.0, low_inclusive=False)
    with pytest.raises(ValueError, match="identifier"):
        Param("not a name", 1.0)
    with pytest.raises(TypeError):
        Param("x", [1.0])


# ------------------------------------------------------------------------------ claim
def test_claim_builds_the_contract_dict():
    c = claim(
        "a-beats-b", "a beats b", "§2.3.1, Fig 2.12", "a is better", np.float64(34.7), ">=", 5
    )
    assert c == {
        "id": "a-beats-b",
        "statement": "a beats b",
        "thesis": {"ref": "§2.3.1, Fig 2.12", "says": "a is better"},
        "measured": 34.7,
        "criterion": {"op": ">=", "threshold": 5.0},
        "holds": True,
        "note": "",
        "kind": "thesis",
    }
    assert type(c["measured"]) is float and type(c["holds"]) is bool
    assert claim("i", "", "", "", 1.0, ">", 1.0)["holds"] is False
    assert claim("i", "", "", "", 1.0, "<=", 1.0)["holds"] is True
    assert claim("i", "", "", "", 0.5, "<", 1.0)["holds"] is True


def test_claim_not_evaluable():
    for measured in (None, math.nan, np.float64("nan")):
        c = claim("i", "s", "r", "t", measured, "<=", 1.0)
        assert c["holds"] is None and c["measured"] is None and c["note"]
    assert claim("i", "s", "r", "t", None, "<=", 1.0, note="run diverged")["note"] == "run diverged"
    with pytest.raises(ValueError):
        claim("i", "s", "r", "t", 1.0, "==", 1.0)


# ------------------------------------------------------------------------------ hash, provenance
def test_parameters_hash_is_canonical_json_sha256():
    params = {"horizon": 20, "dt": 0.001, "mode": "ok", "plot": True}
    reference = hashlib.sha256(b'{"dt":0.001,"horizon":20,"mode":"ok","plot":true}').hexdigest()
    assert parameters_hash(params) == reference
    assert parameters_hash(dict(reversed(list(params.items())))) == reference
    assert parameters_hash({**params, "dt": np.float64(1e-3)}) == reference
    assert parameters_hash({**params, "dt": 0.002}) != reference
    assert parameters_hash({**params, "horizon": 20.0}) != reference  # types are part of it
    with pytest.raises(ValueError):
        parameters_hash({"dt": math.nan})


def test_provenance_fields(monkeypatch):
    p = provenance()
    assert set(p) == {
        "banach",
        "git",
        "jax",
        "jaxlib",
        "x64",
        "python",
        "machine",
        "xla_flags",
        "started",
    }
    assert p["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    assert p["x64"] is True and p["banach"] == "0.1.0"
    assert p["git"] is None or isinstance(p["git"], str)
    assert p["started"].endswith("+00:00")
    import banach.results as results

    def no_git(*a, **k):
        raise FileNotFoundError("git")

    monkeypatch.setattr(results.subprocess, "run", no_git)
    assert provenance()["git"] is None


# ------------------------------------------------------------------------------ registry
class Tiny(Experiment):
    name = "tiny"
    thesis_section = "9.9"
    thesis_figures = ()
    summary = "tiny"
    params = (
        Param("dt", 0.5, unit="s", low=0.0, low_inclusive=False),
        Param("n", 3, low=1, high=100),
    )

    def __init__(self, fail_in=None, units=True):
        self.fail_in = fail_in
        self.units = units
        self.seen_tmp = []

    def check(self, params):
        if params["n"] * params["dt"] > 10:
            raise BadInput(f"n*dt={params['n'] * params['dt']!r}: must be <= 10")

    def run(self, params, quick, progress):
        import xarray as xr

        t = np.arange(params["n"]) * params["dt"]
        attrs = {"units": "m"} if self.units else {}
        ds = xr.Dataset(
            {"x": ("t", np.cos(t), attrs), "k": ("t", np.arange(params["n"]), {"units": "1"})}
        )
        return ExperimentResult(
            runs={
                "only": RunResult(metrics={"m": np.float32(1.5), "bad": math.inf}, data=ds),
                "nodata": RunResult(status="diverged", diverged_at={"step": np.int64(2)}),
            },
            compile_s=0.0,
            run_s=np.float64(0.25),
        )

    def figures(self, result, params, outdir):
        self.seen_tmp.append(outdir)
        (outdir / "f.png").write_bytes(b"\x89PNG")
        if self.fail_in == "figures":
            raise RuntimeError("figures failed")
        if self.fail_in == "interrupt":
            raise KeyboardInterrupt
        return [{"file": str(outdir / "f.png"), "thesis_figure": "9.9", "caption": "c"}]

    def claims(self, result, params):
        if self.fail_in == "claims":
            raise RuntimeError("claims failed")
        return [claim("c", "s", "r", "t", result.runs["only"].metrics["m"], ">", 1.0)]


def test_resolve_defaults_overrides_unknown_and_check():
    exp = Tiny()
    assert exp.resolve({}) == {"dt": 0.5, "n": 3}
    assert exp.resolve({"n": "7", "dt": 0.25}) == {"dt": 0.25, "n": 7}
    with pytest.raises(
        BadInput, match=r"unknown parameter foo=1 for experiment 'tiny': allowed keys: dt, n"
    ):
        exp.resolve({"foo": 1})
    with pytest.raises(BadInput, match=r"n\*dt=15.0"):
        exp.resolve({"n": 30})


def test_registry_register_get(monkeypatch):
    monkeypatch.setattr(experiments, "BUILTIN", ())
    monkeypatch.delenv(experiments.EXTRA_ENV, raising=False)
    exp = Tiny()
    experiments.register(exp)
    try:
        assert experiments.registry()["tiny"] is exp and experiments.get("tiny") is exp
        experiments.register(exp)  # the same object again: fine
        with pytest.raises(ValueError):
            experiments.register(Tiny())
        with pytest.raises(BadInput, match=r"unknown experiment 'x': available: tiny"):
            experiments.get("x")
    finally:
        experiments.unregister("tiny")


def test_registry_builtin_missing_module_is_skipped_other_errors_propagate(monkeypatch):
    monkeypatch.delenv(experiments.EXTRA_ENV, raising=False)
    monkeypatch.setattr(experiments, "BUILTIN", ("not_written_yet",))
    assert "not_written_yet" not in str(experiments.registry())

    class Broken(importlib.abc.MetaPathFinder):  # a module that exists but imports a missing one
        def find_spec(self, name, path=None, target=None):
            if name == "banach.experiments.broken_one":
                raise ModuleNotFoundError(
                    "No module named 'some_missing_dep'", name="some_missing_dep"
                )
            return None

    monkeypatch.setattr(sys, "meta_path", [Broken(), *sys.meta_path])
    monkeypatch.setattr(experiments, "BUILTIN", ("broken_one",))
    with pytest.raises(ModuleNotFoundError, match="some_missing_dep"):
        experiments.registry()


def test_registry_extra_env(monkeypatch, tmp_path):
    monkeypatch.setattr(experiments, "BUILTIN", ())
    (tmp_path / "extra_tiny_mod.py").write_text(
        "from banach.experiments import Experiment, Param\n"
        "class Extra(Experiment):\n"
        "    name, thesis_section, thesis_figures, summary = 'extra', '1', (), 'extra'\n"
        "    params = (Param('x', 1.0),)\n"
        "    def run(self, params, quick, progress): ...\n"
        "    def figures(self, result, params, outdir): return []\n"
        "    def claims(self, result, params): return []\n"
        "EXPERIMENT = Extra()\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv(experiments.EXTRA_ENV, " extra_tiny_mod , ")
    assert list(experiments.registry()) == ["extra"]
    monkeypatch.setenv(experiments.EXTRA_ENV, "no_such_module_xyz")
    with pytest.raises(BadInput, match="cannot import module 'no_such_module_xyz'"):
        experiments.registry()


# ------------------------------------------------------------------------------ output directory
def write(outdir, exp=None, params=None, force=False):
    exp = exp or Tiny()
    params = params or exp.resolve({})
    result = exp.run(params, False, NullProgress())
    return write_experiment(outdir, exp, params, False, result, force=force)


def test_write_experiment_contents(tmp_path):
    import xarray as xr

    out = tmp_path / "a" / "b" / "out"  # parents are created
    exp = Tiny()
    summary = write(out, exp)
    assert summary == load_summary(out)
    text = (out / "summary.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert summary["runs"]["only"]["metrics"] == {"m": 1.5, "bad": None}
    assert summary["runs"]["nodata"] == {
        "status": "diverged",
        "diverged_at": {"step": 2},
        "metrics": {},
        "file": None,
    }
    assert summary["figures"] == [{"file": "f.png", "thesis_figure": "9.9", "caption": "c"}]
    assert summary["claims"][0]["holds"] is True
    assert summary["timing"] == {"compile_s": 0.0, "run_s": 0.25}
    assert summary["dt_check"] is None and summary["cohort"] is None and summary["quick"] is False
    assert sorted(p.name for p in out.iterdir()) == ["f.png", "only.nc", "summary.json"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask  # not mkdtemp's 0700
    with xr.open_dataset(out / "only.nc") as ds:
        assert ds["x"].attrs["units"] == "m" and ds["k"].attrs["units"] == "1"
    # the temporary directory: beside out, named .out.tmp-*, gone afterwards
    (tmp,) = exp.seen_tmp
    assert tmp.parent == out.parent and tmp.name.startswith(".out.tmp-") and not tmp.exists()
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]


@pytest.mark.parametrize(
    "fail_in, error",
    [("figures", RuntimeError), ("claims", RuntimeError), ("interrupt", KeyboardInterrupt)],
)
def test_write_experiment_failure_leaves_old_dir(tmp_path, fail_in, error):
    out = tmp_path / "out"
    write(out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(error):
        write(out, Tiny(fail_in=fail_in), force=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_write_experiment_units_required(tmp_path):
    with pytest.raises(OutputError, match=r"variable\(s\) x carry no 'units'"):
        write(tmp_path / "out", Tiny(units=False))
    assert list(tmp_path.iterdir()) == []


def test_check_output_dir(tmp_path):
    exp = Tiny()
    h = parameters_hash(exp.resolve({}))
    out = tmp_path / "out"
    check_output_dir(out, h, False)  # absent: fine, and nothing is created
    assert not out.exists()
    write(out)
    check_output_dir(out, h, False)  # same parameters
    with pytest.raises(BadInput, match="different parameters"):
        check_output_dir(out, "0" * 64, False)
    check_output_dir(out, "0" * 64, True)
    with pytest.raises(BadInput, match="holds a run of experiment 'tiny', not 'other'"):
        check_output_dir(out, h, False, experiment="other")
    with pytest.raises(BadInput, match="different parameters"):  # write_experiment re-checks
        write(out, params={"dt": 0.25, "n": 3})
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x").write_text("x")
    with pytest.raises(BadInput, match="not a banach output directory"):
        check_output_dir(foreign, h, False)
    check_output_dir(foreign, h, True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(BadInput, match="exists and is not a directory"):
        check_output_dir(tmp_path / "file", h, True)
    with pytest.raises(BadInput, match=r"cannot create it, .*file is not a directory"):
        check_output_dir(tmp_path / "file" / "deeper" / "out", h, False)
    with pytest.raises(BadInput, match="refusing to replace the current directory"):
        check_output_dir(pathlib.Path.cwd(), h, True)
    with pytest.raises(BadInput, match="no summary.json"):
        load_summary(foreign)


def test_get_imports_only_the_named_builtin(monkeypatch):
    import types

    class FakeOne(Tiny):
        name = "fake-one"

    module = types.ModuleType("banach.experiments.fake_one")
    module.EXPERIMENT = FakeOne()
    monkeypatch.setitem(sys.modules, "banach.experiments.fake_one", module)
    monkeypatch.delenv(experiments.EXTRA_ENV, raising=False)

    class Forbidden(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "banach.experiments.heavy_other":
                raise AssertionError("get() imported an unrelated built-in")
            return None

    monkeypatch.setattr(sys, "meta_path", [Forbidden(), *sys.meta_path])
    monkeypatch.setattr(experiments, "BUILTIN", ("heavy_other", "fake_one"))
    assert experiments.get("fake-one") is module.EXPERIMENT


def test_catalog_is_current():
    """The catalogue `banach list` and `banach run NAME --help` read
    (banach/experiments/_catalog.py) matches the built-in modules; regenerate it with `python -c
    "import banach.experiments as e; e.write_catalog()"` after changing an experiment's parameters,
    summary or metrics."""
    from banach.experiments._catalog import CATALOG

    assert experiments.catalog_data() == CATALOG, "stale: run banach.experiments.write_catalog()"
    shown = experiments.catalog()
    for name, exp in experiments.registry().items():
        info = shown[name]
        assert isinstance(info, experiments.ExperimentInfo), name  # not imported
        assert info.params == exp.params and info.summary == exp.summary, name


def test_catalog_of_an_edited_module_imports_it(monkeypatch):
    """A module edited since the catalogue was made is imported (slower, never wrong)."""
    monkeypatch.setattr(experiments, "_source_hash", lambda module: "edited")
    exp = experiments.describe("lti-rhc")
    assert isinstance(exp, Experiment) and exp.name == "lti-rhc"
