"""nmpcgen collect in parts (--jobs, --save-every, --resume), its temporary solver folder, and
nmpcgen train on several datasets and against the config a dataset records."""

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from nmpcgen import cli
from nmpcgen.lab import learn
from nmpcgen.config import load_config
from test_learn import _synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]
QUAD = ROOT / "configs" / "quad_paper.toml"

PLANT = '''
import os
from nmpcgen.lab.sim import SimplifiedSim
from nmpcgen.lab.learn import part_seed


class Interrupted(SimplifiedSim):
    """Drag and noise; with NMPCGEN_TEST_INTERRUPT set, Ctrl-C in the middle of part 2."""
    def __init__(self, airframe, seed):
        super().__init__(airframe, seed=seed)
        self.steps = 0
        self.crash = os.environ.get("NMPCGEN_TEST_INTERRUPT") and seed == part_seed(5, 2)

    def step(self, x, u, dt):
        self.steps += 1
        if self.crash and self.steps == 20:
            raise KeyboardInterrupt
        return super().step(x, u, dt)


def make(config, seed):
    return Interrupted(config.airframe, seed)
'''


@pytest.fixture
def private_tmp(tmp_path, monkeypatch):
    """A temporary directory of our own, so that leftovers of collect can be counted."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    return tmp


def _arrays(ds):
    return [ds.x, ds.u, ds.x_next, ds.z, ds.y, ds.segment]


def test_collect_in_parts_jobs_and_resume(tmp_path, private_tmp, monkeypatch, capsys):
    spec = str(tmp_path / "plant.py") + ":make"
    (tmp_path / "plant.py").write_text(PLANT)
    base = ["collect", "--plant", spec, "--samples", "130", "--save-every", "50", "--seed", "5", "--no-progress"]
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    assert cli.main(base + ["-o", str(one)]) == 0
    assert list(private_tmp.iterdir()) == []  # no temporary solver folders left behind
    solvers = tmp_path / "solver"  # the other runs share one solver: one build
    base += ["--solver-dir", str(solvers)]
    assert cli.main(base + ["-o", str(two), "--jobs", "2"]) == 0
    assert (solvers / "manifest.json").is_file()
    a, b = learn.Dataset.load(one), learn.Dataset.load(two)
    for u, v in zip(_arrays(a), _arrays(b)):  # the result does not depend on --jobs
        np.testing.assert_array_equal(u, v)
    p = a.provenance
    assert len(a) == 130 and p["samples"] == 130 and [q["samples"] for q in p["parts"]] == [50, 50, 30]
    assert [q["seed"] for q in p["parts"]] == [5, learn.part_seed(5, 1), learn.part_seed(5, 2)]
    assert p["plant"]["name"] == "Interrupted" and p["collection"]["save_every"] == 50
    assert len(np.unique(a.segment)) >= 3  # each part is its own flight
    assert not (tmp_path / "one.npz.parts").exists()

    # interrupted in part 2: parts 0 and 1 are on disk, no dataset is written
    out = tmp_path / "resumed.npz"
    monkeypatch.setenv("NMPCGEN_TEST_INTERRUPT", "1")
    assert cli.main(base + ["-o", str(out)]) == 130
    parts = sorted(p.name for p in (tmp_path / "resumed.npz.parts").iterdir())
    assert parts == ["part_0000.npz", "part_0001.npz"] and not out.exists()
    monkeypatch.delenv("NMPCGEN_TEST_INTERRUPT")
    capsys.readouterr()
    # without --resume the parts are neither overwritten nor deleted
    assert cli.main(base + ["-o", str(out)]) == 2
    assert "holds the parts of an unfinished collection; give --resume" in capsys.readouterr().err
    # resuming with other options is refused, naming the part and what differs
    other_seed = [v if v != "5" else "6" for v in base]
    assert cli.main(other_seed + ["-o", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "part_0000.npz is of another collection: seed 5 (this collection: 6)" in err, err
    assert not out.exists()
    # resumed: only part 2 is flown, the dataset equals the uninterrupted one
    assert cli.main(base + ["-o", str(out), "--resume"]) == 0
    assert "resuming, 2 of 3 parts already" in capsys.readouterr().err
    c = learn.Dataset.load(out)
    for u, v in zip(_arrays(a), _arrays(c)):
        np.testing.assert_array_equal(u, v)
    assert c.provenance["collection"]["resumed_parts"] == 2
    assert not (tmp_path / "resumed.npz.parts").exists()


def test_collect_bad_part_options(tmp_path, capsys):
    for opts in (["--jobs", "0", "--save-every", "10"], ["--save-every", "0"], ["--samples", "0"]):
        assert cli.main(["collect", *opts, "-o", str(tmp_path / "x.npz"), "--no-progress"]) == 2
        assert opts[0].lstrip("-").replace("-", "_") in capsys.readouterr().err
    assert cli.main(["collect", "--jobs", "2", "-o", str(tmp_path / "x.npz"), "--no-progress"]) == 2
    assert "jobs: 2 processes need parts to share; give --save-every" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


# ------------------------------------------------------------------------------------------------
# train: several datasets, and the config a dataset records


def _recorded(ds, cfg_path):
    cfg = load_config(cfg_path)
    ds.provenance["config"] = {"name": cfg.name, "source": str(cfg_path), "sha256": cfg.sha256()}
    return ds


TRAIN = ["--max-epochs", "2", "--layers", "1", "--width", "8", "--no-progress"]


def test_train_merges_several_datasets(tmp_path):
    a = _recorded(_synthetic_dataset(400, seed=1), QUAD).save(tmp_path / "a.npz")
    b = _recorded(_synthetic_dataset(300, seed=2), QUAD).save(tmp_path / "b.npz")
    out = tmp_path / "m.pt"
    assert cli.main(["train", str(a), str(b), "-o", str(out), *TRAIN]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["split"]["train"] + report["split"]["val"] == 700
    assert [d["samples"] for d in report["datasets"]] == [400, 300]
    assert report["config_sha256"] == load_config(QUAD).sha256()


def test_train_refuses_a_dataset_of_another_config(tmp_path, capsys):
    other = tmp_path / "other.toml"
    other.write_text(QUAD.read_text().replace('name = "quad"', 'name = "other"', 1) + "\n")
    assert load_config(other).sha256() != load_config(QUAD).sha256()
    data = _recorded(_synthetic_dataset(300), other).save(tmp_path / "d.npz")
    out = tmp_path / "m.pt"
    assert cli.main(["train", str(data), "--config", str(QUAD), "-o", str(out), *TRAIN]) == 2
    err = capsys.readouterr().err
    assert f"dataset {data}: collected for config '{other}'" in err and "--allow-other-config" in err, err
    assert not out.exists()
    assert cli.main(["train", str(data), "--config", str(QUAD), "--allow-other-config", "-o", str(out), *TRAIN]) == 0
    out.unlink()
    # without --config: the recorded config, not quad_paper
    assert cli.main(["train", str(data), "-o", str(out), *TRAIN]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["config_sha256"] == load_config(other).sha256()
    # the recorded config changed since: refused
    other.write_text(other.read_text().replace('name = "other"', 'name = "changed"', 1))
    assert cli.main(["train", str(data), "-o", str(tmp_path / "n.pt"), *TRAIN]) == 2
    assert "has changed since the dataset was collected" in capsys.readouterr().err
    other.unlink()
    assert cli.main(["train", str(data), "-o", str(tmp_path / "n.pt"), *TRAIN]) == 2
    assert "which is not there now; give --config" in capsys.readouterr().err
    # no record at all: --config is needed
    bare = _synthetic_dataset(300).save(tmp_path / "bare.npz")
    assert cli.main(["train", str(bare), "-o", str(tmp_path / "n.pt"), *TRAIN]) == 2
    assert f"dataset {bare}: records no config" in capsys.readouterr().err
    # datasets of two configs without --config
    shutil.copy(QUAD, other)
    two = _recorded(_synthetic_dataset(300), QUAD).save(tmp_path / "q.npz")
    other.write_text(QUAD.read_text().replace('name = "quad"', 'name = "other"', 1) + "\n")
    assert cli.main(["train", str(data), str(two), "-o", str(tmp_path / "n.pt"), *TRAIN]) == 2
    assert "collected for different configs" in capsys.readouterr().err
    assert not (tmp_path / "n.pt").exists()
