"""Byte identity of generated artefacts: a guard for refactorings that must not change the C.

Three artefacts (nominal from ``configs/quad_paper.toml``, ``taylor`` and ``c-taylor`` with
``examples/residual_n3_32.pt``) are generated (no compilation) and every file's sha256 is compared
with ``tests/data/identity_hashes.json``.

A change that is *meant* to alter the generated artefact (a feature, a fix of the C) records the
new hashes deliberately and commits them with the change::

    .venv/bin/python tests/test_identity.py --record

and says in its commit message why the artefact changed.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HASHES = ROOT / "tests" / "data" / "identity_hashes.json"
CONFIG = ROOT / "configs" / "quad_paper.toml"
MODEL = ROOT / "examples" / "residual_n3_32.pt"
#: artefact name -> (model or None, backend)
ARTEFACTS = {"nominal": (None, "taylor"), "taylor": (MODEL, "taylor"), "c-taylor": (MODEL, "c-taylor")}
RECORD = "tests/test_identity.py --record"


def artefact_hashes(kind: str, out_dir: Path) -> dict[str, str]:
    """Generate artefact ``kind`` into ``out_dir``; returns {relative path: sha256} of every file."""
    import nmpcgen

    model, backend = ARTEFACTS[kind]
    out = nmpcgen.generate(CONFIG, model, out_dir / kind, backend=backend)
    return {
        p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file()
    }


def _recorded() -> dict:
    return json.loads(HASHES.read_text())


def _check(kind: str, tmp_path: Path) -> None:
    want = _recorded()[kind]
    got = artefact_hashes(kind, tmp_path)
    how = (
        f"if this change is meant to alter the generated artefact, record the new hashes with "
        f"`.venv/bin/python {RECORD}` and commit tests/data/identity_hashes.json with it"
    )
    assert sorted(got) == sorted(want), (
        f"{kind}: files differ: extra {sorted(set(got) - set(want))}, missing {sorted(set(want) - set(got))}; {how}"
    )
    changed = [name for name in want if got[name] != want[name]]
    assert not changed, f"{kind}: generated files changed: {changed}; {how}"


def test_identity_nominal(tmp_path):
    _check("nominal", tmp_path)


def test_identity_taylor(tmp_path):
    _check("taylor", tmp_path)


def test_identity_c_taylor(tmp_path):
    _check("c-taylor", tmp_path)


def record() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        data = {kind: artefact_hashes(kind, Path(tmp)) for kind in ARTEFACTS}
    HASHES.parent.mkdir(parents=True, exist_ok=True)
    HASHES.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    print(
        f"recorded {sum(len(v) for v in data.values())} file hashes of {len(data)} artefacts in "
        f"{HASHES.relative_to(ROOT)}"
    )


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(f"usage: python {RECORD}")
    sys.path.insert(0, str(ROOT))
    record()
