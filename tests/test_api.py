"""nmpcgen as a library and a command (issue 20): package data, ``init``, ``--version``, help text of every
option, the public API's docstrings, ``Solver.__repr__``, the context manager, device errors."""

import argparse
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import nmpcgen
from nmpcgen import resources
from nmpcgen.cli import main, make_parser
from nmpcgen.errors import ConfigError, InputError, ModelError, NmpcgenError, SolverError

from conftest import constant_reference, hover_state


def run_cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "nmpcgen", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300
    )


# ------------------------------------------------------------------------------ package data
def test_shipped_configs_and_example_model_resolve():
    assert {"quad_paper.toml", "race_quad.toml", "double_integrator.toml"} <= set(resources.config_names())
    cfg = nmpcgen.load_config(resources.config_file("quad_paper"))
    assert cfg.name == "quad"
    assert resources.example_model().stat().st_size > 1000
    with pytest.raises(ConfigError, match="'nope'.*expected one of.*quad_paper.toml"):
        resources.config_file("nope")


def test_missing_example_model_is_a_model_error(monkeypatch, tmp_path):
    monkeypatch.setattr(resources, "_data_dir", lambda package: tmp_path)  # an install without package data
    with pytest.raises(ModelError, match="example residual model is missing"):
        resources.example_model()
    # the demo does not fall back to a nominal-only flight
    args = argparse.Namespace(config=None, model=None, nominal=False, output=str(tmp_path / "out"))
    monkeypatch.setattr(resources, "config_file", lambda name="quad_paper.toml": Path("configs") / name)
    from nmpcgen.lab.demo import run_demo

    with pytest.raises(ModelError, match="example residual model is missing"):
        run_demo(args)
    assert not (tmp_path / "out").exists()


def test_init_copies_and_never_overwrites(tmp_path):
    assert main(["init", str(tmp_path / "p")]) == 0
    cfg, model = tmp_path / "p" / "quad_paper.toml", tmp_path / "p" / "residual_n3_32.pt"
    assert cfg.read_bytes() == resources.config_file().read_bytes()
    assert model.read_bytes() == resources.example_model().read_bytes()
    cfg.write_text(cfg.read_text().replace('name = "quad"', 'name = "mine"'))
    assert main(["init", str(tmp_path / "p")]) == 2  # the user's edit survives
    assert 'name = "mine"' in cfg.read_text()
    assert main(["init", str(tmp_path / "q"), "--config", "double_integrator", "--no-model"]) == 0
    assert [p.name for p in (tmp_path / "q").iterdir()] == ["double_integrator.toml"]
    assert main(["init", str(tmp_path / "r"), "--config", "nope"]) == 2
    assert not (tmp_path / "r").exists()
    (tmp_path / "file").write_text("x")
    assert main(["init", str(tmp_path / "file")]) == 2


# ------------------------------------------------------------------------------ CLI
def test_version_and_plain_top_level_help(tmp_path):
    r = run_cli("--version", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == f"nmpcgen {nmpcgen.__version__}"
    r = run_cli("--help", cwd=tmp_path)
    assert r.returncode == 0
    for raw in ("``", ":class:", ":func:", "**"):
        assert raw not in r.stdout, raw
    for cmd in ("init", "build", "inspect", "pack", "demo", "bench", "collect", "train", "eval"):
        assert f"    {cmd} " in r.stdout, cmd
    assert "exit codes" in r.stdout


def _all_parsers(parser):
    yield parser.prog, parser
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            for name, sp in act.choices.items():
                yield from _all_parsers(sp)


def test_every_option_has_help_text():
    missing = []
    for prog, parser in _all_parsers(make_parser()):
        for act in parser._actions:
            if isinstance(act, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if not (act.help or "").strip():
                missing.append(f"{prog} {'/'.join(act.option_strings) or act.dest}")
    assert not missing, missing


def test_inspect_rows_are_unique(tmp_path, configs_dir, capsys):
    out = tmp_path / "n"
    assert main(["build", str(configs_dir / "quad_paper.toml"), "-o", str(out)]) == 0
    capsys.readouterr()
    assert main(["inspect", str(out)]) == 0
    labels = [line.split()[0] for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(labels) == len(set(labels)), labels


# ------------------------------------------------------------------------------ Python API
PUBLIC_MODULES = [
    "nmpcgen",
    "nmpcgen.config",
    "nmpcgen.errors",
    "nmpcgen.pipeline",
    "nmpcgen.solver",
    "nmpcgen.resources",
    "nmpcgen.cli",
    "nmpcgen.deploy",
]


def _public_members():
    import importlib

    for modname in PUBLIC_MODULES:
        mod = importlib.import_module(modname)
        names = getattr(mod, "__all__", None) or [n for n in vars(mod) if not n.startswith("_")]
        for n in names:
            obj = getattr(mod, n)
            if not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            home = obj.__module__ == modname or modname == "nmpcgen"  # defined here, or the top level's API
            if home and obj.__module__.startswith("nmpcgen"):
                yield f"{modname}.{n}", obj
                if inspect.isclass(obj):
                    for mn, m in vars(obj).items():
                        if mn.startswith("_") or not (inspect.isfunction(m) or isinstance(m, property)):
                            continue
                        yield f"{modname}.{n}.{mn}", m


def test_every_public_name_has_a_docstring():
    names = dict(_public_members())
    assert "nmpcgen.Solver.set_reference" in names and "nmpcgen.load" in names
    undocumented = sorted(n for n, obj in names.items() if not (inspect.getdoc(obj) or "").strip())
    assert not undocumented, undocumented


def test_all_error_classes_are_exported():
    import nmpcgen.errors as E

    classes = {n for n, c in vars(E).items() if inspect.isclass(c) and issubclass(c, NmpcgenError)}
    assert classes <= set(nmpcgen.__all__), classes - set(nmpcgen.__all__)
    assert nmpcgen.InputError is InputError
    assert (Path(nmpcgen.__file__).parent / "py.typed").is_file()


def test_bad_device_names_the_device(gen_dir, configs_dir):
    art = gen_dir / "h20_device"
    nmpcgen.build(nmpcgen.load_config(configs_dir / "quad_paper.toml"), None, art)
    for bad in ("cudaa", "gpu", "cpu:x"):
        with pytest.raises(InputError, match=rf"device: expected 'cpu', 'cuda' or 'cuda:N', got '{bad}'"):
            nmpcgen.load(art, device=bad)
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="sees no CUDA device"):
            nmpcgen.load(art, device="cuda")


def test_repr_and_context_manager_free_the_c_memory(gen_dir, configs_dir):
    cfg = nmpcgen.load_config(configs_dir / "quad_paper.toml")
    art = gen_dir / "h20_ctx"
    nmpcgen.build(cfg, None, art)
    x0, yref = hover_state(p=(0, 0, 1)), constant_reference(cfg)
    with nmpcgen.load(art) as s:
        assert repr(s) == "<nmpcgen.Solver 'quad' nx=13 nu=4 N=10 dt=0.1 backend=nominal device='cpu'>"
        u = s.step(x0, yref)
        assert np.all(np.isfinite(u)) and not s.closed
    assert s.closed and repr(s).endswith(", closed>")
    with pytest.raises(SolverError, match="the solver is closed"):
        s.feedback(x0)
    s.close()  # twice is harmless
    # the same artefact loads again, and an exception inside the block still frees it
    with pytest.raises(RuntimeError):
        with nmpcgen.load(art) as s2:
            raise RuntimeError("inside")
    assert s2.closed


# ------------------------------------------------------------------------------ documentation
def test_generated_references_cover_the_code():
    import dataclasses
    from nmpcgen import reference
    from nmpcgen.artefact import STATUSES
    from nmpcgen.codegen import prototypes

    text = reference.config_reference()
    for table, cls, fields in reference.config_tables():
        if table:
            assert f"### `[{table}]`" in text
        for f in fields:
            assert f"| `{f.name}` |" in text, (table, f.name)
    assert {t for t, _, _ in reference.config_tables()} >= {"", "airframe", "ocp", "residual", "qp"}
    from nmpcgen.config import Config

    assert {f.name for f in dataclasses.fields(Config)} - {"source"} <= {
        f.name for _, _, fs in reference.config_tables() for f in fs
    } | {t for t, _, _ in reference.config_tables()}
    assert "(no description)" not in text
    cli = reference.cli_reference()
    for prog, parser in _all_parsers(make_parser()):
        for act in parser._actions:
            for opt in act.option_strings:
                if opt not in ("-h", "--help", "--version"):
                    assert f"`{opt}" in cli or f", {opt}" in cli, (prog, opt)
    c = reference.c_api_reference("quad")
    assert all(f"`{proto}`" in c for _, proto in prototypes("quad"))
    assert all(f"`QUAD_{st}`" in c for st, _, _ in STATUSES)
    page = reference.expand("a\n<!-- nmpcgen:config-reference -->\nb")
    assert page.startswith("a\n### Top level") and page.endswith("\nb")


def test_constraints_guide_lists_every_kind_key_and_run_time_parameter():
    """docs/constraints.md's table of kinds against nmpcgen.constraints: a row per kind, every key the
    parser accepts for it, and the run-time parameters the built layout gives it."""
    import re

    from nmpcgen import constraints as C
    from nmpcgen.config import Config

    text = (Path(__file__).resolve().parents[1] / "docs" / "constraints.md").read_text()
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^\| `([a-z]+)` \|(.*)\|(.*)\|(.*)\|$", line)
        if m and m.group(1) in C.KINDS:
            rows[m.group(1)] = (m.group(2), m.group(4))
    assert set(rows) == set(C.KINDS), sorted(set(C.KINDS) ^ set(rows))
    for kind, (keys, _) in rows.items():
        for key, _, _ in C.KINDS[kind] + C.STRUCTURAL.get(kind, ()):
            assert f"`{key}`" in keys, (kind, key)
    for key in C.COMMON_KEYS:
        assert re.search(rf"^\| (`[a-z0-9]+`, )*`{key}`( |,)", text, re.M), key
    examples = {
        "state": {"states": ["pz"], "min": [0.2], "max": [5.0]},
        "tilt": {"max_deg": 30},
        "speed": {"max": 5.0},
        "sphere": {"centre": [1.0, 0.0, 1.0], "radius": 0.5},
        "cylinder": {"centre": [1.0, 0.0], "radius": 0.5},
    }
    assert set(examples) == set(C.KINDS) - {"expression"}
    for kind, params in examples.items():
        lay = C.layout(Config(constraints=[dict(kind=kind, **params)]))
        fields = {p["field"] for p in lay.to_dict()["params"]}
        listed = set(re.findall(r"`([a-z_]+)`", rows[kind][1]))
        assert fields <= listed, (kind, fields, listed)


def test_docs_build_with_warnings_as_errors(tmp_path):
    """mkdocs build --strict: a broken link, a missing page or an API name that no longer exists fails."""
    pytest.importorskip("mkdocs", reason="the docs extra is not installed: run make setup")
    pytest.importorskip("mkdocstrings", reason="the docs extra is not installed: run make setup")
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    config = (tmp_path / "site" / "config" / "index.html").read_text()
    assert "ocp" in config and "max_iter" in config and "nmpcgen:config-reference" not in config
    api = (tmp_path / "site" / "python-api" / "index.html").read_text()
    assert "set_reference" in api and "InputError" in api and ":class:<code>" not in api


# ------------------------------------------------------------------------------ pictures
def _labelled_y_ticks(ax):
    ax.figure.canvas.draw()
    lo, hi = sorted(ax.get_ylim())
    return [t.get_text() for t, v in zip(ax.get_yticklabels(), ax.get_yticks()) if lo <= v <= hi and t.get_text()]


@pytest.mark.parametrize("kind", ["gp", "mlp_narrow", "mlp_wide"])
def test_training_plots_have_readable_y_axes(kind):
    import matplotlib.pyplot as plt
    from nmpcgen.lab.learn import report_figure

    it = np.arange(150)
    if kind == "gp":  # negative bounds of both signs, the case whose symlog axis had one tick
        report = {
            "name": "GP-20",
            "iterations": {"x": list(-2 + 3 * np.exp(-it / 20)), "z": list(0.5 + np.exp(-it / 10))},
        }
    else:
        scale = 1.2 if kind == "mlp_narrow" else 1e3
        ep = [
            {
                "epoch": i,
                "train": 0.01 * (1 + (scale - 1) * np.exp(-i / 10)),
                "val": 0.012 * (1 + (scale - 1) * np.exp(-i / 12)),
            }
            for i in range(40)
        ]
        report = {"name": "N-3-32", "epochs": ep, "best_epoch": 39}
    fig = report_figure(report)
    try:
        labels = _labelled_y_ticks(fig.axes[0])
        assert len(labels) >= 3, labels
        assert fig.axes[0].get_ylabel() and fig.axes[0].get_xlabel()
    finally:
        plt.close(fig)
