"""Record the reference logs and print (or write) their SHA-256 hashes.

The reference logs pin the bytes a recipe and seed produce: ``tests/test_reference_logs.py``
records the same missions with the current code and compares each log's SHA-256 with
``reference_logs.json``. Regenerate the file (only when a change of the log bytes is intended,
e.g. a new schema version or a new configuration key, and say so in the commit message) with::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=$PWD python tests/reference/make_reference_logs.py --write

What is recorded (``pursuit-replay record`` with these arguments, each into its own folder):

* ``demo``: the built-in ``demo`` recipe (chained mass, ``record_field = true``), every
  controller (NC, PC and IL channels), ``--instances 1 --r-phi 0.82``;
* ``demo-TL`` / ``demo-GE``: the same recipe with ``[channel] lossy = "TL"`` and ``"GE"``
  (``burst_length = 3.0``), the lossy controllers only;
* ``kuroshio``: the built-in ``kuroshio-front`` recipe (a field dataset),
  ``--instances 1 --controllers loners,naive --r-phi 0.82``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "reference_logs.json"

LOSSY = "naive,all-or-none,mixed-loss"


def _variant_recipe(folder: Path, lossy: str, burst: float | None) -> str:
    from recorders.recipes import builtin_recipes

    text = builtin_recipes()["demo"].read_text()
    line = 'lossy = "IL"'
    assert line in text, "the demo recipe no longer has its [channel] lossy line"
    new = f'lossy = "{lossy}"' + (f"\nburst_length = {burst}" if burst is not None else "")
    path = folder / f"demo-{lossy}.toml"
    path.write_text(text.replace(line, new))
    return str(path)


def variants(folder: Path) -> dict[str, list[str]]:
    """Variant name -> ``pursuit-replay record`` arguments (without ``--out``)."""
    return {
        "demo": ["demo", "--instances", "1", "--r-phi", "0.82"],
        "demo-TL": [_variant_recipe(folder, "TL", None), "--instances", "1", "--r-phi", "0.82",
                    "--controllers", LOSSY],
        "demo-GE": [_variant_recipe(folder, "GE", 3.0), "--instances", "1", "--r-phi", "0.82",
                    "--controllers", LOSSY],
        "kuroshio": ["kuroshio-front", "--instances", "1", "--controllers", "loners,naive",
                     "--r-phi", "0.82"],
    }


def hashes(out: Path) -> list[str]:
    """Sorted SHA-256 of every ``.mcap`` under ``out`` (file names may change, bytes may not)."""
    return sorted(hashlib.sha256(p.read_bytes()).hexdigest() for p in out.rglob("*.mcap"))


def record_all(workdir: Path, only: list[str] | None = None) -> dict[str, list[str]]:
    from pursuit_replay.cli import main

    out: dict[str, list[str]] = {}
    for name, argv in variants(workdir).items():
        if only and name not in only:
            continue
        folder = workdir / name
        rc = main(["record", *argv, "--out", str(folder)])
        if rc != 0:
            raise SystemExit(f"record {name} exited {rc}")
        out[name] = hashes(folder)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help=f"write {REFERENCE.name}")
    args = parser.parse_args()
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        print("set OPENBLAS_NUM_THREADS=1 (the logs must not depend on BLAS threads)",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        got = record_all(Path(tmp))
        commands = {k: "pursuit-replay record " + " ".join(v).replace(tmp + "/", "")
                    for k, v in variants(Path(tmp)).items()}
    doc = {"regenerate": "OPENBLAS_NUM_THREADS=1 python tests/reference/make_reference_logs.py "
                         "--write", "commands": commands, "sha256": got}
    text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
    if args.write:
        REFERENCE.write_text(text)
        print(f"wrote {REFERENCE}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
